"""The run in Foxglove (or Lichtblick): one scene builder for a recording, a running world and
a Zenoh observer (README *Viewing a run*).

A run is shown as *frames* (:class:`Frame`: one tick's truth, the controllers' diagnostics,
the channel's and the processes' events), built one way (``frames``) and turned into
messages by one :class:`View` (``scene``):

* ``/scene`` (``foxglove.SceneUpdate``, one per published tick): each AUV as a sphere of
  diameter d_safe (two spheres touch at exactly d_safe), its label, a velocity arrow, its
  sensing disk (radius r_i, Eq. 12), its partition cell Omega_i (Eq. 14, from
  :func:`agent.coverage.partition` on the true positions: the controller's own code, never a
  second implementation) and its trail;
* ``/scene/static`` (``foxglove.SceneUpdate``, once and again for every new subscriber): the
  domain Q, the density phi as a coloured grid, the obstacles and their safety rings at
  r_o + d_safe (Eq. 44);
* ``/agent/<i>`` (JSON with a JSON schema, ``auvswarm.AgentState``): R_i, T_i (Eq. 15-16),
  the cell area, u, the QP slack (Eq. 50), h_min, the packet age, distances;
* ``/swarm`` (JSON, ``auvswarm.SwarmState``): ccost_cv and its log10, MAD, MOD and the
  current distances against d_safe (Table 2 metrics, ``world.truth.metrics``);
* ``/channel`` and ``/events`` (``foxglove.Log``): packet deliveries and drops with their
  reason (docs/channel.md), process events (kills, freezes, restarts, deaths, joins).

Timestamps are simulated time (t = 0 at the epoch). The sinks: an MCAP file
(:func:`export_mcap` in ``mcap``, from ``world.truth.recording.load_run``), the Foxglove
WebSocket server of a running world (:class:`LiveView` in ``live``, fed by
``world.truth.loop.run_loop`` every tick) and the one of a Zenoh observer (:func:`watch` in
``observer``, frames rebuilt from the run's ``obs`` and ``cmd`` traffic).
The live server binds to loopback unless told otherwise: the Foxglove WebSocket protocol has
no authentication.
"""

from world.tools.viewer.frames import Frame, ViewSpec, frame_from_tick, frames_from_run
from world.tools.viewer.live import LiveView, layout, live_view, parse_hostport
from world.tools.viewer.mcap import export_mcap
from world.tools.viewer.observer import check_credentials, watch
from world.tools.viewer.scene import (AGENT_FIELDS, CHANNEL_TOPIC, DEFAULT_PORT, EVENTS_TOPIC, SCENE_TOPIC,
                                      STATIC_TOPIC, SWARM_FIELDS, SWARM_TOPIC, View, agent_topic)

__all__ = [
    "AGENT_FIELDS", "SWARM_FIELDS", "STATIC_TOPIC", "SCENE_TOPIC", "SWARM_TOPIC", "CHANNEL_TOPIC", "EVENTS_TOPIC",
    "ViewSpec", "Frame", "View", "LiveView", "export_mcap", "frames_from_run", "frame_from_tick", "agent_topic",
    "layout", "live_view", "parse_hostport", "check_credentials", "watch", "DEFAULT_PORT",
]
