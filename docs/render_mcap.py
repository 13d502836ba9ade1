"""Draw scenes of an ``auvswarm export`` MCAP file with matplotlib, from the messages alone
(the plain ``mcap`` reader and ``mcap-protobuf-support``): the proof that the file holds what
a viewer needs (README *Viewing a run*, docs/figures/viewer_scenes.png).

    python docs/render_mcap.py RUN.mcap OUT.png [--ticks first,last]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.collections import LineCollection, PolyCollection  # noqa: E402
from matplotlib.patches import Circle  # noqa: E402
from mcap.reader import make_reader  # noqa: E402
from mcap_protobuf.decoder import DecoderFactory  # noqa: E402


def _rgba(c) -> tuple:
    return (c.r, c.g, c.b, c.a)


def read_scenes(path: str | Path, picks: list[str]) -> tuple:
    """The static scene, the /scene messages at ``picks`` ("first", "last" or a tick index)
    and the /swarm series (for the titles)."""
    static, scenes, swarm = None, [], {}
    with open(path, "rb") as f:
        r = make_reader(f, decoder_factories=[DecoderFactory()])
        for _, ch, msg, dec in r.iter_decoded_messages(topics=["/scene/static", "/scene"]):
            if ch.topic == "/scene/static" and static is None:
                static = dec
            elif ch.topic == "/scene":
                scenes.append((msg.log_time, dec))
    with open(path, "rb") as f:
        for _, ch, msg in make_reader(f).iter_messages(topics=["/swarm"]):
            swarm[msg.log_time] = json.loads(msg.data)
    out = []
    for p in picks:
        i = 0 if p == "first" else len(scenes) - 1 if p == "last" else int(p)
        out.append(scenes[i])
    return static, out, swarm


def draw(ax, static, scene, swarm_row) -> None:
    """One scene: every primitive the export writes, drawn from the message fields."""
    for e in static.entities:
        for tri in e.triangles:
            pts = np.array([(q.x, q.y) for q in tri.points]).reshape(-1, 3, 2)
            cols = np.array([_rgba(c) for c in tri.colors]).reshape(-1, 3, 4)[:, 0]
            ax.add_collection(PolyCollection(pts, facecolors=cols, edgecolors="none", zorder=0))
        for cyl in e.cylinders:
            ax.add_patch(Circle((cyl.pose.position.x, cyl.pose.position.y), cyl.size.x / 2, color=_rgba(cyl.color),
                                zorder=2))
        for ln in e.lines:
            pts = np.array([(q.x, q.y) for q in ln.points])
            if ln.type == 1:  # LineLoop
                pts = np.vstack([pts, pts[:1]])
            ax.plot(pts[:, 0], pts[:, 1], color=_rgba(ln.color), lw=1.2, ls="--" if e.id.startswith("obstacle") else "-",
                    zorder=3)
    for e in scene.entities:
        for cyl in e.cylinders:  # sensing disk
            ax.add_patch(Circle((cyl.pose.position.x, cyl.pose.position.y), cyl.size.x / 2, color=_rgba(cyl.color),
                                zorder=1))
        for ln in e.lines:
            pts = np.array([(q.x, q.y) for q in ln.points])
            if ln.type == 2:  # LineList: the partition cell
                ax.add_collection(LineCollection(pts.reshape(-1, 2, 2), colors=[_rgba(ln.color)], linewidths=1.6,
                                                 zorder=4))
            else:  # the trail
                ax.plot(pts[:, 0], pts[:, 1], color=_rgba(ln.color), lw=1.0, zorder=4)
        for sp in e.spheres:
            ax.add_patch(Circle((sp.pose.position.x, sp.pose.position.y), sp.size.x / 2, color=_rgba(sp.color),
                                zorder=6))
        for ar in e.arrows:
            q = ar.pose.orientation
            yaw = 2 * np.arctan2(q.z, q.w)
            L = ar.shaft_length + ar.head_length
            if L > 1.0:
                ax.arrow(ar.pose.position.x, ar.pose.position.y, L * np.cos(yaw), L * np.sin(yaw), width=12,
                         head_width=60, head_length=min(ar.head_length, 0.5 * L), color=_rgba(ar.color), zorder=7,
                         length_includes_head=True)
        for tx in e.texts:
            ax.text(tx.pose.position.x, tx.pose.position.y, tx.text, fontsize=7, zorder=8)
    t = scene.entities[0].timestamp.seconds + scene.entities[0].timestamp.nanos * 1e-9
    cv = swarm_row.get("ccost_cv") if swarm_row else None
    ax.set_title(f"t = {t:.1f} s" + (f", ccost_cv = {cv:.2g}" if cv is not None else ""), fontsize=9)
    ax.set_aspect("equal")
    ax.autoscale_view()
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")


def render(path: str | Path, out: str | Path, picks: list[str] = ("first", "last")) -> Path:
    static, scenes, swarm = read_scenes(path, list(picks))
    fig, axes = plt.subplots(1, len(scenes), figsize=(5.2 * len(scenes), 5.4), squeeze=False)
    for ax, (lt, sc) in zip(axes[0], scenes):
        draw(ax, static, sc, swarm.get(lt))
    fig.suptitle(f"{Path(path).name}: /scene and /scene/static drawn from the MCAP messages", fontsize=10)
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("mcap")
    ap.add_argument("out")
    ap.add_argument("--ticks", default="first,last", help="comma-separated: first, last or tick indices")
    a = ap.parse_args(argv)
    print(render(a.mcap, a.out, a.ticks.split(",")))
    return 0


if __name__ == "__main__":
    sys.exit(main())
