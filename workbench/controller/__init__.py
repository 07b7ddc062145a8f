"""The learned EMS as a real-time controller: an exported policy run in onnxruntime, without torch.

A controller folder holds ``policy.onnx`` (raw observation in physical units -> normalised action) and
``controller.json`` (:mod:`~workbench.controller.spec`: features, action map, vehicle, SOC bounds,
provenance); ``workbench export --run ID`` writes one (:mod:`workbench.agents.export`) and logs it to the
run. :class:`OnnxController` (:mod:`~workbench.controller.policy`) decides one step, safe at its
inputs; :func:`run_cycles` (:mod:`~workbench.controller.sil`) drives cycles closed loop through the env
with the metrics and trajectory of ``workbench evaluate``. The package lies outside
:mod:`workbench.agents`, whose import loads torch and stable-baselines3: importing this one loads
neither (tests/test_controller.py checks it in a fresh interpreter).
"""

from __future__ import annotations

from workbench.controller.policy import POLICY, Decision, OnnxController, engine_torque_nm
from workbench.controller.sil import ARTIFACT_PATH, ControllerRun, load_controller, run_cycle, run_cycles
from workbench.controller.spec import (
    POLICY_FILE,
    SPEC_FILE,
    ControllerSpec,
    Feature,
    observation_features,
    read_spec,
)

__all__ = [
    "ARTIFACT_PATH",
    "POLICY",
    "POLICY_FILE",
    "SPEC_FILE",
    "ControllerRun",
    "ControllerSpec",
    "Decision",
    "Feature",
    "OnnxController",
    "engine_torque_nm",
    "load_controller",
    "observation_features",
    "read_spec",
    "run_cycle",
    "run_cycles",
]
