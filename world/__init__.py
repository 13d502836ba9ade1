"""auvswarm.world: the truth.

Layers: ``scenario`` (TOML -> frozen dataclasses), ``dynamics`` (exact ZOH double
integrator, Eq. 10), ``metrics`` (Table 2 from ground truth), ``recording`` (append-only
run recording), ``sim`` (the pure world transition), engines (in-process, Zenoh lockstep,
Zenoh real-time), ``plots`` (the paper's figures) and ``cli``.
"""
