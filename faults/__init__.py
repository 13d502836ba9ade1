"""auvswarm.faults: the imperfect sea (``channel``: acoustic channel models) and the
imperfect processes (``process``: scheduled kill / freeze / restart)."""
