"""auvswarm.agent: the AUV.

Layers: ``coverage`` (density, modified Voronoi partition, workloads, cost gradient;
Sec. 2.3 and 3.1) and ``safety`` (CBF rows, Eq. 39-49, and the slack QP, Eq. 50) are
pure functions; ``controllers`` combines them into ``step(observation) -> decision``;
``node`` is the asyncio process around a controller (no mathematics there).
"""
