"""The truth: the scenario, the world's state and its transition, the metrics, the run loop and
its recording (docs/architecture.md "Layers"). Imports nothing of world.engines or world.tools."""
