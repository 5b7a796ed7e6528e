"""Configuration of a training run: the schema, the methods, a task's defaults, overrides.

- :mod:`hdtsil.config.schema`: :class:`RunConfig`, :class:`AgentConfig` and their sections;
- :mod:`hdtsil.config.algos`: the one list of methods (:data:`ALGO_SPECS`);
- :mod:`hdtsil.config.presets`: a task's default run config from its family's presets;
- :mod:`hdtsil.config.convert`: JSON, ``path=value`` overrides, field docs for CLIs.
"""

from hdtsil.config.algos import ALGO_SPECS, ALGOS, FLAT_ALGOS, AlgoSpec, algo_spec, uses_demo
from hdtsil.config.convert import (
    RESUMABLE,
    apply_overrides,
    changed_fields,
    convert,
    field_docs,
    from_dict,
    leaf_fields,
    load_json,
    parse_override,
    parse_schedule,
    save_json,
    to_dict,
)
from hdtsil.config.presets import default_config_for, generic_agent_config
from hdtsil.config.scalars import parse_scalar
from hdtsil.config.schema import (
    AgentConfig,
    ConfigError,
    ExplorationConfig,
    HierConfig,
    ImitationConfig,
    RunConfig,
    Seeds,
    SVPGConfig,
    component_seeds,
)

__all__ = [
    "ALGOS",
    "ALGO_SPECS",
    "FLAT_ALGOS",
    "RESUMABLE",
    "AgentConfig",
    "AlgoSpec",
    "ConfigError",
    "ExplorationConfig",
    "HierConfig",
    "ImitationConfig",
    "RunConfig",
    "SVPGConfig",
    "Seeds",
    "algo_spec",
    "apply_overrides",
    "changed_fields",
    "component_seeds",
    "convert",
    "default_config_for",
    "field_docs",
    "from_dict",
    "generic_agent_config",
    "leaf_fields",
    "load_json",
    "parse_override",
    "parse_scalar",
    "parse_schedule",
    "save_json",
    "to_dict",
    "uses_demo",
]
