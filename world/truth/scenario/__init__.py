"""Scenarios: TOML -> frozen, validated dataclasses.

- ``model``      the frozen dataclasses below :class:`Scenario` and the cross-field rules
- ``loader``     :func:`load_scenario` / :func:`parse_scenario` (validation from the fields'
  declarations, ``bus.declare``) and the swarm's per-agent forms
- ``overrides``  ``--set KEY=VALUE`` (:func:`apply_override`) and the command line's shorthands
- ``output``     :func:`scenario_to_dict`, :func:`canonical_json`, :func:`digest`, :func:`dumps_toml`
- ``start``      the seed streams and the initial state, drawn in the safe set
- ``derived``    values derived from a scenario (vehicle parameters, density mass, target ratio)

Every error is a :class:`~world.errors.ScenarioError` naming the key path, the expected and the
found value (``faults.channel.dropout: expected a number in [0, 1], found 1.5``).

Seeds: :func:`seed_streams` spawns the run's ``numpy.random.SeedSequence(seed)`` into 4
children, in this order: ``[0]`` start positions, ``[1]`` acoustic channel, ``[2]`` process
faults, ``[3]`` agents; child ``[3]`` is spawned again into N children, one per agent (agent i
gets ``agents[i]``). A fifth child ``[4]`` (spawn key ``(4,)``, so the first four are the same
with or without it) draws the per-agent swarm lists given as a seeded distribution
(:func:`per_agent_values`), one grandchild per key in the order of ``PER_AGENT_KEYS``.

Per-agent lists (``PER_AGENT_KEYS``: ``swarm.capability``, ``r_sense_m``, ``v_max_mps``,
``u_max_mps2``): besides a number (not ``capability``) or a list of N, a one-key table resolved
to N values before validation (:func:`per_agent_values`): ``{pattern = [...]}`` cycled to N,
``{linspace = [a, b]}`` N evenly spaced values, ``{uniform = [low, high]}`` and
``{choice = [...]}`` N seeded draws. The resolved scenario holds the N values.
"""

from world.truth.scenario.derived import density_mass_m2, obstacle_arrays, target_ratio, vehicle_params
from world.truth.scenario.loader import (
    PER_AGENT_FORMS, load_scenario, parse_scenario, per_agent_stream, per_agent_values,
)
from world.truth.scenario.model import (
    ENGINES, PER_AGENT_KEYS, Density, Domain, Faults, ObstacleSpec, Partition, RunOptions, Scenario, Swarm,
)
from world.truth.scenario.output import canonical_json, digest, dumps_toml, scenario_to_dict
from world.truth.scenario.overrides import apply_override, parse_value, shorthand_overrides
from world.truth.scenario.start import SeedStreams, initial_state, seed_streams, start_capacity, start_clearance

