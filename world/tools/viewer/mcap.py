"""``auvswarm export``: a recording as an MCAP file for Foxglove (README *Viewing a run*)."""

from __future__ import annotations

from pathlib import Path

from world.tools.viewer.frames import ViewSpec, frames_from_run
from world.tools.viewer.scene import View


def export_mcap(run_dir: str | Path, path: str | Path, *, overwrite: bool = False,
                progress: bool | None = None) -> dict:
    """Convert the recording in ``run_dir`` into an MCAP file at ``path``: the static scene
    at t = 0, then every tick's scene, series and logs in simulated time. Returns counts."""
    import foxglove
    from foxglove.mcap import MCAPWriteOptions

    from world.truth.loop import progress_bar
    from world.truth.recording import load_run
    from world.truth.scenario import parse_scenario

    run = load_run(run_dir)
    spec = ViewSpec.from_scenario(parse_scenario(run.scenario, source=str(run_dir)))
    path = Path(path)
    if path.exists() and not overwrite:
        from world.errors import RecordingError

        raise RecordingError(f"--mcap: expected a file that does not exist yet, found {path}")
    ctx = foxglove.Context()
    writer = foxglove.open_mcap(path, allow_overwrite=True, context=ctx,
                                writer_options=MCAPWriteOptions(compression_threads=0))
    bar = progress_bar(progress, total=run.n_ticks, unit="tick", leave=False)
    try:
        view = View(spec, ctx)
        view.publish_static(float(run.t[0]) if run.n_ticks else 0.0)
        n = 0
        for f in frames_from_run(run):
            view.track(f.t, f.p)
            view.publish(f)
            n += 1
            if bar is not None and n % 100 == 0:
                bar.update(100)
    finally:
        if bar is not None:
            bar.close()
        writer.close()
    return {"ticks": n, "path": str(path), "bytes": path.stat().st_size, "cell_failures": view.cell_failures}
