"""Every MLflow run tag and Optuna user attribute the workbench writes or reads, in one place.

Writers (the agents, the baseline suite, the study runner and its trial functions) and readers (the
figures, the study results and status, the runner's resume) name a tag only through these constants,
so a reader cannot ask for a tag that no writer sets (``tests/test_tags.py`` checks both: every tag
read is written somewhere, and no ``"workbench.<name>"`` literal is left outside this module).

Three groups: MLflow run tags (strings on runs), Optuna attributes (JSON values on trials and studies of
the study storage), and the factor tags ``factor.<name>`` of a study's agent and trial runs.
"""

from __future__ import annotations

# --- MLflow run tags --------------------------------------------------------------------------------

# Agent runs (workbench.agents) and baseline runs (workbench.baselines.suite).
ROLE = "workbench.role"  # expert | student | scratch | baseline | study | trial | leaderboard
SEED = "workbench.seed"  # the run's random seed (agents; trial runs of grid cells: the cell's seed)
SPLIT_ID = "workbench.split_id"  # the data layer's id of the source/target split an expert trained on
CYCLE = "workbench.cycle"  # the target cycle id of a student/scratch run or of a baseline run
INIT = "workbench.init"  # how a run's network started: expert | hidden | scratch
EXPERT_RUN_ID = "workbench.expert_run_id"  # a student's expert run (where its parameters came from)
EVALUATED_PREFIX = "workbench.evaluated."  # + cycle id: "true" once the run was evaluated on that cycle
FAILURE_REASON = "failure_reason"  # why a FAILED run failed (divergence, exception, trial failure)
PARENT_RUN_ID = "mlflow.parentRunId"  # MLflow's own nesting tag: the run this one is nested under
BASELINE = "workbench.baseline"  # the baseline's name: dp | ecms | aecms | rule
OBJECTIVE = "workbench.objective"  # the objective a baseline optimised: reward (eq. 7) | fuel
BASELINE_KEY = "workbench.baseline_key"  # content key of a cached baseline run (baselines.suite)
VEHICLE_HASH = "workbench.vehicle_hash"  # content hash of the run's vehicle (workbench.data.vehicles)
TRAINER = "workbench.trainer"  # "vectorised" on agent runs of a vectorised trainer (absent: SB3)
GROUP_SIZE = "workbench.group_size"  # on a vectorised agent run: how many agents trained in its group

# Study runs (workbench.studies): parent, trial and the agent runs nested under a trial.
STUDY = "workbench.study"  # the study definition's name (source_count, ..., tune_ppo)
PROFILE = "workbench.profile"  # the budget profile: quick | paper
STORAGE = "workbench.storage"  # short id of the Optuna storage the run was made for
OPTUNA_STUDY = "workbench.optuna_study"  # the Optuna study name (<study>-<profile>) of a parent run
CLAIM = "workbench.claim"  # "<optuna study>#<trial number>": the Optuna trial that owns the run
TRIAL = "workbench.trial"  # the owning trial's number within its study
CONFIG_FILE = "workbench.config_file"  # the config file the study resolved, or "(defaults)"
RUN_CELL = "workbench.cell"  # the grid cell key (n_source=20,target=TDC1,...,seed=0) of a run
TRIAL_STATUS = "workbench.trial_status"  # done | failed | pruned | interrupted | superseded | incomplete
EXPERT_KEY = "workbench.expert_key"  # the expert registry key an expert run was trained for
STUDENT_KEY = "workbench.student_key"  # the student registry key a student/scratch run was trained for
STUDENT_RUN_ID = "workbench.student_run_id"  # on a trial run: the (maybe shared) student run it used
STUDENT_SHARED = "workbench.student_shared"  # on a trial run: trained (here) | reused (another trial's)
TUNING = "workbench.tuning"  # "true" on the expert runs of a PPO tuning trial
TARGET = "workbench.target"  # on a study's baseline run: the study's name of its target (TDC1, ...)
CAUSAL = "workbench.causal"  # on a study's baseline run: "true" if it decides from the past only
BASELINE_RUNS = "workbench.baseline_runs"  # on a parent run: JSON {target: {baseline: run id}}
# on a leaderboard run (workbench.studies.leaderboard): JSON {strategy key: its study's parent run id}
LEADERBOARD_STUDIES = "workbench.leaderboard_studies"
VEHICLE = "workbench.vehicle"  # on a leaderboard run: the name of the vehicle its board ran on

# --- Optuna attributes -------------------------------------------------------------------------------

# Trial attributes of the claim protocol (workbench.studies.storage), on study and registry trials.
SLOT = "workbench.slot"  # the slot a trial belongs to: a grid cell key, "tpe" or a registry key
STATUS = "workbench.status"  # the workbench status of a finished trial (done, failed, interrupted, ...)
REASON = "workbench.failure_reason"  # why a trial failed, was pruned or does not count
HEARTBEAT = "workbench.heartbeat"  # unix time of the claiming worker's last heartbeat
HOST = "workbench.host"  # host name of the claiming worker
PID = "workbench.pid"  # process id of the claiming worker
CLAIMANT = "workbench.claimant:"  # + "<host>:<pid>": a worker about to claim a WAITING trial (unix time)

# Trial attributes of a study's trials (workbench.studies.runner).
METRICS = "workbench.metrics"  # the trial's metrics (JSON: NaN as null)
TIMINGS = "workbench.timings"  # wall-clock seconds per phase (expert_s, student_s, eval_s, trial_s, ...)
INFO = "workbench.info"  # extra facts of the trial (expert/student run ids, keys, split id, ...)
CELL = "workbench.cell"  # the grid cell of an enqueued trial: {"levels": {...}, "seed": int}
RUN_ID = "workbench.mlflow_run_id"  # the trial's MLflow run
REFERENCE = "workbench.reference"  # marks a tune study's paper-defaults reference trial

# Trial attributes of the expert and student registries (workbench.studies.experts).
REGISTRY_RUN_ID = "workbench.run_id"  # the MLflow run of the computed expert or student
REGISTRY_RESULT = "workbench.result"  # the shared result (metrics, info) stored with that run id
GROUP_TIMING = (
    "workbench.group_timing"  # a registry trial trained in a group: {study, phase, agents, train_s, eval_s}
)
EVAL_SECONDS = "workbench.eval_s"  # a held-out evaluation claim (workbench-evaluations): its seconds

# Study attributes.
RETRY_BELOW = "workbench.retry_below"  # failed trials numbered below this do not count (--retry-failed)
DEF_HASH = "workbench.definition_hash"  # hash of the definition and profile the study was created with
CFG_HASH = "workbench.config_hash"  # hash of the resolved config (without tracking) it was created with
TOTAL = "workbench.total"  # the study's slot count (grid cells or TPE trials)
PARENT_ATTR = "workbench.mlflow_parent_run_id"  # the study's MLflow parent run
PARENT_URI_ATTR = "workbench.mlflow_uri"  # the resolved MLflow store that parent run lives in
BASELINES_ATTR = "workbench.baselines"  # the study's baselines per target (workbench.studies.baselines)

# --- factor tags -------------------------------------------------------------------------------------

FACTOR_PREFIX = "factor."  # + factor name: a grid cell's level of that factor (trial and agent runs)


def evaluated_tag(cycle_id: str) -> str:
    """The tag that marks a run as evaluated on ``cycle_id``."""
    return f"{EVALUATED_PREFIX}{cycle_id}"


def claimant_attr(host: str, pid: int) -> str:
    """The trial attribute by which worker ``pid`` on ``host`` names itself before it takes a trial."""
    return f"{CLAIMANT}{host}:{pid}"


def factor_tag(factor: str) -> str:
    """The tag that holds a run's level of study factor ``factor`` (``factor.n_source``, ...)."""
    return f"{FACTOR_PREFIX}{factor}"
