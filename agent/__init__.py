"""auvswarm.agent: the AUV.

Layers: ``coverage`` (density, modified Voronoi partition, workloads, cost gradient;
Sec. 2.3 and 3.1), ``cbf`` (the CBF rows, Eq. 39-49), ``qp`` (the slack QP, Eq. 50) and
``safety`` (the filter over them) are pure functions or hold only their own state; ``controllers`` combines them into ``step(observation) -> decision``;
``node`` is the asyncio process around a controller (no mathematics there).
"""
