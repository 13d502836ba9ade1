"""The Foxglove WebSocket server of a running world or an observer (docs/viewer.md "Live"). It
binds to loopback unless told otherwise: the protocol has no authentication."""

from __future__ import annotations

import sys
import time

from world.tools.viewer.frames import Frame, ViewSpec, frame_from_tick
from world.tools.viewer.scene import DEFAULT_PORT, STATIC_TOPIC, View


def parse_hostport(text: str, *, name: str = "--foxglove") -> tuple[str, int]:
    """``PORT`` or ``HOST:PORT`` (host default 127.0.0.1: the server has no authentication);
    ``ValueError`` worded ``<name>: expected ..., found ...``."""
    host, sep, port = str(text).rpartition(":")
    host = host.strip("[]") if sep else "127.0.0.1"
    try:
        p = int(port)
    except ValueError:
        p = -1
    if not 0 <= p <= 65535 or (sep and not host):
        raise ValueError(f"{name}: expected PORT or HOST:PORT with a port in 0 .. 65535, found {text!r}")
    return host, p


class _Subscribers:
    """The server listener: counts subscriptions, asks for the static scene again when a
    client subscribes to it (a Foxglove server keeps no history)."""

    def __init__(self):
        self.count = 0
        self.static_due = True

    def on_subscribe(self, client, channel) -> None:  # a server thread
        self.count += 1
        if channel.topic == STATIC_TOPIC:
            self.static_due = True

    def on_unsubscribe(self, client, channel) -> None:
        self.count = max(0, self.count - 1)


class LiveView:
    """A Foxglove WebSocket server showing a running world, a run loop sink. With no client
    subscribed a tick costs only ``View.track``; with one, every tick's series and logs and a
    scene at most every ``scene_period_s`` of wall time."""

    def __init__(self, spec: ViewSpec, host: str = "127.0.0.1", port: int = DEFAULT_PORT, *,
                 scene_period_s: float = 0.05, name: str = "auvswarm", announce: bool = True):
        import foxglove

        self.ctx = foxglove.Context()
        self.listener = _Subscribers()
        try:
            self.server = foxglove.start_server(name=name, host=host, port=port, context=self.ctx,
                                                server_listener=self.listener)
        except Exception as exc:  # the SDK raises its own error type for a taken port
            from world.errors import EngineError

            raise EngineError(f"--foxglove: cannot serve on {host}:{port} ({exc})") from None
        self.view = View(spec, self.ctx)
        self.scene_period_s = float(scene_period_s)
        self._next_scene = 0.0
        self._events_seen = 0
        self.published = 0
        self.host, self.port = host, int(self.server.port)
        if announce:
            print(f"viewer: Foxglove WebSocket server on ws://{host}:{self.port} (no authentication"
                  + ("; loopback only" if host in ("127.0.0.1", "::1", "localhost") else "") + ")",
                  file=sys.stderr, flush=True)

    def tick(self, world, res) -> None:
        self.view.track(res.t, res.p)
        if self.listener.count == 0:
            return
        new = world.process_events[self._events_seen:]
        self._events_seen += len(new)
        self.show(frame_from_tick(res, new))

    # a sink of the run loop (world.truth.loop.Sink): it shows the packet events; whoever opened
    # the view closes it
    events = True
    on_tick = tick

    def on_close(self, world, summary) -> None:
        pass

    def show(self, f: Frame) -> None:
        """Publish frame ``f`` (scene when due) to the subscribed clients."""
        if self.listener.static_due:
            self.listener.static_due = False
            self.view.publish_static(f.t)
        now = time.monotonic()
        scene = now >= self._next_scene and self.view.scene.has_sinks()
        if scene:
            self._next_scene = now + self.scene_period_s
        self.view.publish(f, scene=scene)
        self.published += 1

    def close(self) -> None:
        self.server.stop()

