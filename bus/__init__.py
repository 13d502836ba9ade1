"""auvswarm.bus: the wire. The only package that imports zenoh or msgpack.

Layers: ``messages`` (typed frozen values, pure Python) <- ``schema`` (bytes <-> messages,
strict validation) <- ``keys`` (key expressions) <- ``credentials`` (a run's identities, join
files, run CAs) <- ``session`` (Zenoh configuration, authentication and access rules).
"""
