"""One typed configuration schema for the workbench.

Every tunable value lives in a frozen dataclass of :mod:`workbench.config.schema`. A configuration is
built from four layers with a fixed precedence: the dataclass defaults < the environment (MLflow's own
variables, :data:`ENV_VARS`) < a TOML or YAML file < CLI overrides (``section.key=value``).
:func:`resolve` also says which layer each value came from. Unknown keys are errors naming the valid
ones; a wrong type names the field and the value. Values are parsed by type, never evaluated.

:mod:`workbench.config.schema` holds the sections and which keys decide a result,
:mod:`workbench.config.loading` the layers, the parsing and the dict views; this package re-exports both.
"""

from workbench.config.loading import (
    ENV_VARS,
    SOURCE_DEFAULT,
    SOURCE_SET,
    VEHICLE_KEYS_RENAMED,
    ResolvedConfig,
    flatten,
    from_mapping,
    load_config,
    merge,
    neutral_keys,
    read_file,
    replace,
    resolve,
    result_dict,
    result_sections,
    setup_dict,
    to_dict,
)
from workbench.config.schema import (
    IDENTITY_NAMES,
    MOVED_KEYS,
    OMITTED_AT_DEFAULT,
    RESULT_NEUTRAL,
    VECTORISED_ALGOS,
    AgentConfig,
    CloneConfig,
    ConfigError,
    DataConfig,
    EnvConfig,
    GuidedConfig,
    OfflineConfig,
    OffPolicyConfig,
    PPOConfig,
    TrackingConfig,
    WorkbenchConfig,
    identifies,
    identity_name,
)

__all__ = [
    "ENV_VARS",
    "IDENTITY_NAMES",
    "MOVED_KEYS",
    "OMITTED_AT_DEFAULT",
    "RESULT_NEUTRAL",
    "SOURCE_DEFAULT",
    "SOURCE_SET",
    "VECTORISED_ALGOS",
    "VEHICLE_KEYS_RENAMED",
    "AgentConfig",
    "CloneConfig",
    "ConfigError",
    "DataConfig",
    "EnvConfig",
    "GuidedConfig",
    "OffPolicyConfig",
    "OfflineConfig",
    "PPOConfig",
    "ResolvedConfig",
    "TrackingConfig",
    "WorkbenchConfig",
    "flatten",
    "from_mapping",
    "identifies",
    "identity_name",
    "load_config",
    "merge",
    "neutral_keys",
    "read_file",
    "replace",
    "resolve",
    "result_dict",
    "result_sections",
    "setup_dict",
    "to_dict",
]
