"""Scenarios: TOML -> frozen, validated dataclasses (docs/scenarios.md; one module per step,
each saying what it holds). Every error is a :class:`~world.errors.ScenarioError` naming the key
path, the expected and the found value."""

from world.truth.scenario.derived import density_mass_m2, density_of, obstacle_arrays, target_ratio, vehicle_params
from world.truth.scenario.loader import (
    PER_AGENT_FORMS, load_scenario, parse_scenario, per_agent_stream, per_agent_values,
)
from world.truth.scenario.model import (
    ENGINES, PER_AGENT_KEYS, Density, Domain, Faults, ObstacleSpec, Partition, RunOptions, Scenario, Swarm,
)
from world.truth.scenario.output import canonical_json, digest, dumps_toml, scenario_to_dict
from world.truth.scenario.overrides import apply_override, parse_value, shorthand_overrides
from world.truth.scenario.start import SeedStreams, initial_state, seed_streams, start_capacity, start_clearance

