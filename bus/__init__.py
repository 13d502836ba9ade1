"""auvswarm.bus: the wire, the only package that imports zenoh or msgpack; its modules:
docs/architecture.md, "Layers"."""
