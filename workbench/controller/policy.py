"""The exported policy as a real-time controller: ``policy.onnx`` in onnxruntime, guarded at its inputs.

:class:`OnnxController` decides one step from the raw observation (``controller.json``'s features, in
physical units): it checks the inputs, runs the graph (one thread) and maps the action to the engine
torque request with ``controller.json``'s action map. It never returns a NaN torque. The safe-input
rules, first match wins (each counted in :attr:`OnnxController.warnings`, logged once per kind):

* ``soc_invalid``: SOC NaN or infinite -> charge: ``safe_inputs.charge_action`` (1.0, the full torque
  request on the operating line; the powertrain's projection caps it at the MG1 and battery limits);
* ``soc_low``: SOC below the vehicle's ``soc_min`` -> charge;
* ``soc_high``: SOC above the vehicle's ``soc_max`` -> electric drive: ``safe_inputs.electric_action``
  (-1.0, engine off);
* ``<feature>_invalid``: another feature NaN or infinite -> charge if SOC < ``soc_ref``, else electric;
* ``<feature>_out_of_range``: a finite feature outside its valid range -> the policy's action on the
  value clipped to the range (counted, not replaced);
* ``action_invalid``: the graph's output not finite -> charge if SOC < ``soc_ref``, else electric.

Imports numpy, onnxruntime and the workbench's env layer only: no torch, no stable-baselines3.
"""

from __future__ import annotations

import collections
import logging
import math
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import numpy.typing as npt
import onnxruntime as ort

from workbench.controller.spec import INPUT_NAME, OUTPUT_NAME, POLICY_FILE, ControllerSpec, read_spec

log = logging.getLogger(__name__)

POLICY = "policy"  # Decision.rule of a step the policy decided with every input valid


class Decision(NamedTuple):
    """One step's decision: the normalised action, the engine torque request (Nm) and the rule that
    gave it (:data:`POLICY`, or a safe-input rule of the module docstring)."""

    action: float
    engine_torque_nm: float
    rule: str


def session(path: Path) -> ort.InferenceSession:
    """An onnxruntime session of ``path`` on the CPU, one thread, every graph optimisation."""
    options = ort.SessionOptions()
    options.intra_op_num_threads = 1
    options.inter_op_num_threads = 1
    options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    return ort.InferenceSession(str(path), sess_options=options, providers=["CPUExecutionProvider"])


def engine_torque_nm(action: float, action_map: dict[str, Any]) -> float:
    """The engine torque request (Nm) of a normalised action under ``controller.json``'s action map
    (its ``formula``; the same values as :func:`workbench.envs.action_to_engine_torque_nm`)."""
    a = min(max(action, -1.0), 1.0)
    top = float(action_map["max_torque_nm"])
    name = action_map["name"]
    if name == "linear":
        return (a + 1.0) * (0.5 * top)
    if name == "on-off":
        low = float(action_map["engine_on_min_torque_nm"])
        return 0.0 if a <= 0.0 else low + a * (top - low)
    if a < float(action_map["engine_on_threshold_action"]):
        return 0.0
    power_kw = (a + 1.0) * (0.5 * float(action_map["top_power_kw"]))
    return float(np.interp(power_kw, action_map["ool_power_kw"], action_map["ool_torque_nm"]))


class OnnxController:
    """The learned EMS of one controller folder (``policy.onnx`` + ``controller.json``)."""

    def __init__(self, folder: Path) -> None:
        self.folder = Path(folder)
        self.spec: ControllerSpec = read_spec(self.folder)
        policy = self.folder / POLICY_FILE
        if not policy.is_file():
            raise ValueError(f"{policy}: no such file; export the run with `workbench export --run ID`")
        self.session = session(policy)
        inputs = self.session.get_inputs()
        if [i.name for i in inputs] != [INPUT_NAME] or inputs[0].shape[-1] != self.spec.n_features:
            raise ValueError(
                f"{policy}: expected one input {INPUT_NAME!r} of {self.spec.n_features} features "
                f"(controller.json), got {[(i.name, i.shape) for i in inputs]}"
            )
        self.warnings: collections.Counter[str] = collections.Counter()
        self._input = np.zeros((1, self.spec.n_features), dtype=np.float32)
        self._low = np.array([f.valid_low for f in self.spec.features])
        self._high = np.array([f.valid_high for f in self.spec.features])
        self._names = [f.name for f in self.spec.features]
        self._soc = self._names.index("soc")
        self._charge = self.spec.safe_inputs["charge_action"]
        self._electric = self.spec.safe_inputs["electric_action"]

    def policy_action(self, observation: npt.NDArray[np.float32]) -> npt.NDArray[np.float32]:
        """The graph's actions for a batch of raw observations (float32, ``[batch, n_features]``),
        without the input checks."""
        out: npt.NDArray[np.float32] = self.session.run([OUTPUT_NAME], {INPUT_NAME: observation})[0]
        return out

    def decide(self, observation: npt.ArrayLike) -> Decision:
        """One step's :class:`Decision` from one raw observation (``n_features`` values)."""
        x = np.asarray(observation, dtype=np.float64).reshape(-1)
        if x.size != self.spec.n_features:
            raise ValueError(
                f"observation has {x.size} values; the controller reads {self.spec.n_features}: "
                + ", ".join(self._names)
            )
        soc = float(x[self._soc])
        if not math.isfinite(soc):
            return self._fallback("soc_invalid", self._charge)
        if soc < self.spec.soc_min:
            return self._fallback("soc_low", self._charge)
        if soc > self.spec.soc_max:
            return self._fallback("soc_high", self._electric)
        finite = np.isfinite(x)
        if not finite.all():
            bad = self._names[int(np.flatnonzero(~finite)[0])]
            return self._fallback(f"{bad}_invalid", self._sustaining(soc))
        outside = (x < self._low) | (x > self._high)
        if outside.any():
            for i in np.flatnonzero(outside).tolist():
                self._warn(f"{self._names[i]}_out_of_range")
            x = np.clip(x, self._low, self._high)
        self._input[0] = x
        action = float(self.policy_action(self._input)[0, 0])
        if not math.isfinite(action):
            return self._fallback("action_invalid", self._sustaining(soc))
        return Decision(action, engine_torque_nm(action, self.spec.action_map), POLICY)

    def _sustaining(self, soc: float) -> float:
        return self._charge if soc < self.spec.soc_ref else self._electric

    def _fallback(self, rule: str, action: float) -> Decision:
        self._warn(rule)
        return Decision(action, engine_torque_nm(action, self.spec.action_map), rule)

    def _warn(self, rule: str) -> None:
        if not self.warnings[rule]:
            log.warning("controller %s: safe-input rule %s applied (counted from here on)", self.folder, rule)
        self.warnings[rule] += 1
