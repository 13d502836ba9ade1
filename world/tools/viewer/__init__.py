"""The run in Foxglove (or Lichtblick), docs/viewer.md: ``frames`` (what a tick shows), ``scene``
(frames -> Foxglove messages), and its sinks ``mcap`` (a recording), ``live`` (a running world)
and ``observer`` (a Zenoh observer)."""
