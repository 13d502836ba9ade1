"""auvswarm.decl: how a parameter is declared and checked (``fields``), below every other package."""
