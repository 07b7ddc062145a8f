"""``make bench-controller``: what one decision of the learned EMS costs, beside the classical controllers.

A PPO with the paper's network (``PPOConfig`` defaults: 64x64 tanh) trains one rollout (one epoch) in a
temporary MLflow store (or ``--run`` names a run of the configured store), is exported
(:mod:`workbench.agents.export`), and drives ``--cycle`` once closed loop (the observations to decide
on). Then, in this one process on one thread, each decides ``--decisions`` single observations after
``--warmup`` untimed ones, every decision timed on its own (``time.perf_counter_ns``):

* the ONNX policy in onnxruntime (``InferenceSession.run`` on the raw observation);
* the whole ONNX controller step (input checks, the graph, the action map:
  :meth:`~workbench.controller.OnnxController.decide`);
* the same policy through torch (the module the graph was exported from, ``torch.inference_mode``);
* SB3's ``predict(deterministic=True)`` on the env's normalised observation;
* A-ECMS and the rule (:mod:`workbench.baselines`), on the cycle's action table (built untimed).

Printed: median, p99 and max wall-clock in µs, and median and p99 of the thread's CPU time (which
leaves out waits for a core when other jobs share the machine; the load average is printed beside),
the graph's size and the resident memory (VmRSS, VmHWM) of a fresh interpreter with the ONNX controller
(:mod:`workbench.controller`), of one with onnxruntime and numpy only, and of this process (torch and
SB3 loaded), then the ratios to the ONNX policy and the goals: p99 <= :data:`GOAL_P99_US` µs and at least
:data:`GOAL_SPEED_UP` times faster than SB3's ``predict`` (median and p99). ``--markdown FILE`` writes the
table as markdown too.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import onnx
import torch

from workbench import agents
from workbench.agents.export import export_run, raw_policy
from workbench.baselines._actions import build_action_table
from workbench.baselines.ecms import aecms_controller
from workbench.baselines.rule import rule_controller
from workbench.config import WorkbenchConfig, load_config
from workbench.controller import OnnxController, run_cycle
from workbench.controller.spec import POLICY_FILE, normalise
from workbench.data import load_cycle
from workbench.data.vehicles import load_powertrain
from workbench.paths import git_sha
from workbench.tracking import cpu_info

GOAL_P99_US = 50.0
GOAL_SPEED_UP = 10.0


def _latencies_us(
    decide: Callable[[int], object], n: int, warmup: int, period: int
) -> tuple[np.ndarray[Any, Any], np.ndarray[Any, Any]]:
    """Per-decision wall-clock and thread CPU time of ``decide(i % period)`` in µs, ``n`` timed after
    ``warmup`` untimed. The CPU time leaves out the time the thread waited for a core (other jobs)."""
    for i in range(warmup):
        decide(i % period)
    wall = np.empty(n)
    cpu = np.empty(n)
    clock, thread = time.perf_counter_ns, time.thread_time_ns
    for i in range(n):
        c0 = thread()
        t0 = clock()
        decide(i % period)
        wall[i] = clock() - t0
        cpu[i] = thread() - c0
    return wall / 1000.0, cpu / 1000.0


def _load_average() -> str:
    return " ".join(Path("/proc/loadavg").read_text().split()[:3])


def _memory_kib() -> dict[str, int]:
    """VmRSS and VmHWM of this process in KiB (``/proc/self/status``)."""
    out = {}
    for line in Path("/proc/self/status").read_text().splitlines():
        key, _, value = line.partition(":")
        if key in ("VmRSS", "VmHWM"):
            out[key] = int(value.split()[0])
    return out


_ORT_ONLY = """
import json, sys
import numpy as np
from workbench.controller import OnnxController
c = OnnxController(sys.argv[1])
x = np.array([10.0, 0.5, 0.6])
for _ in range(1000):
    c.decide(x)
status = dict(l.split(":", 1) for l in open("/proc/self/status").read().splitlines() if ":" in l)
heavy = [m for m in ("torch", "stable_baselines3") if m in sys.modules]
print(json.dumps({k: int(status[k].split()[0]) for k in ("VmRSS", "VmHWM")} | {"heavy": heavy}))
"""


_SESSION_ONLY = """
import json, sys
import numpy as np
import onnxruntime as ort
o = ort.SessionOptions()
o.intra_op_num_threads = o.inter_op_num_threads = 1
s = ort.InferenceSession(sys.argv[1], sess_options=o, providers=["CPUExecutionProvider"])
x = np.array([[10.0, 0.5, 0.6]], dtype=np.float32)
for _ in range(1000):
    s.run(["action"], {"observation": x})
status = dict(l.split(":", 1) for l in open("/proc/self/status").read().splitlines() if ":" in l)
print(json.dumps({k: int(status[k].split()[0]) for k in ("VmRSS", "VmHWM")} | {"heavy": []}))
"""


def _fresh_memory(script: str, arg: Path) -> dict[str, Any]:
    """Resident memory of a fresh interpreter running ``script`` (1000 decisions) on ``arg``."""
    done = subprocess.run(
        [sys.executable, "-c", script, str(arg)], capture_output=True, text=True, check=True
    )
    result: dict[str, Any] = json.loads(done.stdout.strip().splitlines()[-1])
    return result


def _trained_run(args: argparse.Namespace, store: Path) -> tuple[WorkbenchConfig, str]:
    if args.run:
        return load_config(None, []), str(args.run)
    uri = f"sqlite:///{store / 'mlflow.db'}"
    # the paper's network, one rollout and one epoch: what a decision costs does not depend on the weights
    overrides = [f"tracking.mlflow_uri={uri}", "tracking.experiment=bench-controller", "ppo.n_epochs=1"]
    cfg = load_config(None, overrides)
    steps = cfg.ppo.n_steps * cfg.ppo.n_envs
    result = agents.train(cfg, [load_cycle(args.cycle)], seed=0, steps=steps)
    if result.status != "FINISHED":
        raise SystemExit(f"bench-controller: training failed: {result.failure_reason}")
    return cfg, result.run_id


def _row(
    name: str, us: tuple[np.ndarray[Any, Any], np.ndarray[Any, Any]], reference: float | None
) -> dict[str, Any]:
    wall, cpu = us
    p99 = float(np.percentile(wall, 99))
    return {
        "controller": name,
        "median_us": float(np.median(wall)),
        "p99_us": p99,
        "max_us": float(np.max(wall)),
        "cpu_median_us": float(np.median(cpu)),
        "cpu_p99_us": float(np.percentile(cpu, 99)),
        "p99_vs_onnx": p99 / reference if reference else 1.0,
    }


def _verdict(met: bool) -> str:
    return "met" if met else "NOT met"


def main(argv: list[str]) -> None:
    """Run the benchmark; ``argv`` are the arguments after ``python -m workbench.bench controller``."""
    parser = argparse.ArgumentParser(prog="python -m workbench.bench controller", description=__doc__)
    parser.add_argument("--cycle", default="udds", help="cycle whose observations are decided (udds)")
    parser.add_argument("--decisions", type=int, default=20_000, help="timed decisions each (20000)")
    parser.add_argument("--warmup", type=int, default=2_000, help="untimed decisions first (2000)")
    parser.add_argument("--run", default=None, help="bench this run of the configured store instead")
    parser.add_argument("--markdown", type=Path, default=None, help="also write the table here")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    load_before = _load_average()
    with tempfile.TemporaryDirectory(prefix="workbench-bench-controller-") as tmp:
        cfg, run_id = _trained_run(args, Path(tmp))
        folder = Path(tmp) / "controller"
        export = export_run(run_id, cfg, out=folder, log=False)
        controller = OnnxController(folder)
        cycle = load_cycle(args.cycle)
        run = run_cycle(controller, cycle)
        raw = run.observations.astype(np.float32)
        rows32 = [raw[i : i + 1] for i in range(len(raw))]
        raw64 = list(run.observations)
        normalised = list(normalise(run.observations, controller.spec.features))
        tensors = [torch.from_numpy(r.copy()) for r in rows32]
        model = agents.load_model(run_id, cfg)
        module = raw_policy(model, controller.spec.features)
        env = controller.spec.env
        pt = load_powertrain(env.vehicle)
        table = build_action_table(pt, cycle)
        socs = run.trajectory["soc"].to_list()
        aecms = aecms_controller(table, "fuel", env)
        rule = rule_controller(table, env.initial_soc)
        period = len(raw)
        n, warm = args.decisions, args.warmup

        def torch_decide(i: int) -> object:
            with torch.inference_mode():
                return module(tensors[i])

        timings = {
            "ONNX policy, onnxruntime (session.run)": _latencies_us(
                lambda i: controller.policy_action(rows32[i]), n, warm, period
            ),
            "ONNX controller step (checks + graph + action map)": _latencies_us(
                lambda i: controller.decide(raw64[i]), n, warm, period
            ),
            "same policy, torch": _latencies_us(torch_decide, n, warm, period),
            "SB3 predict(deterministic=True)": _latencies_us(
                lambda i: model.predict(normalised[i], deterministic=True), n, warm, period
            ),
            "A-ECMS": _latencies_us(lambda i: aecms(i, socs[i]), n, warm, period),
            "rule": _latencies_us(lambda i: rule(i, socs[i]), n, warm, period),
        }
        onnx_p99 = float(np.percentile(next(iter(timings.values()))[0], 99))
        rows = [_row(name, us, onnx_p99) for name, us in timings.items()]
        here = _memory_kib()
        ort_only = _fresh_memory(_ORT_ONLY, folder)
        session_only = _fresh_memory(_SESSION_ONLY, folder / POLICY_FILE)
        sizes = {
            "policy.onnx": (folder / POLICY_FILE).stat().st_size,
            "controller.json": (folder / "controller.json").stat().st_size,
        }
        zip_path = Path(tmp) / "model.zip"
        model.save(zip_path)
        sizes["SB3 model.zip"] = zip_path.stat().st_size
        graph = onnx.load(str(folder / POLICY_FILE))
        params = sum(int(np.prod(t.dims)) for t in graph.graph.initializer)
    sb3 = next(r for r in rows if r["controller"].startswith("SB3"))
    onnx_row = rows[0]
    speed_up_median = sb3["median_us"] / onnx_row["median_us"]
    speed_up_p99 = sb3["p99_us"] / onnx_row["p99_us"]
    cpu_speed_up = sb3["cpu_median_us"] / onnx_row["cpu_median_us"]
    lines = [
        f"cycle {cycle.cycle_id} ({period} observations), {n} timed decisions each after {warm} warm-up, "
        f"1 thread; CPU {cpu_info()['model']} ({cpu_info()['cores']} logical cores); git {git_sha()}; "
        f"load average before {load_before}, after {_load_average()}; graph vs predict max |diff| "
        f"{export.max_abs_diff:.2g}",
        "",
        "| controller | median µs | p99 µs | max µs | CPU median µs | CPU p99 µs | p99 / ONNX policy |",
        "|---|---|---|---|---|---|---|",
    ]
    lines += [
        f"| {r['controller']} | {r['median_us']:.1f} | {r['p99_us']:.1f} | {r['max_us']:.1f} | "
        f"{r['cpu_median_us']:.1f} | {r['cpu_p99_us']:.1f} | {r['p99_vs_onnx']:.2f} |"
        for r in rows
    ]
    lines += [
        "",
        "| model and memory | value |",
        "|---|---|",
        f"| graph parameters (ONNX initializers: actor and normalisation) | {params} |",
        *(f"| {name} | {size / 1024:.1f} KiB |" for name, size in sizes.items()),
        f"| RSS, fresh interpreter with the ONNX controller only (torch loaded: "
        f"{bool(ort_only['heavy'])}) | {ort_only['VmRSS'] / 1024:.0f} MiB "
        f"(peak {ort_only['VmHWM'] / 1024:.0f}) |",
        f"| RSS, fresh interpreter with onnxruntime and numpy only (the session) | "
        f"{session_only['VmRSS'] / 1024:.0f} MiB (peak {session_only['VmHWM'] / 1024:.0f}) |",
        f"| RSS, this process (torch, SB3, onnxruntime) | {here['VmRSS'] / 1024:.0f} MiB "
        f"(peak {here['VmHWM'] / 1024:.0f}) |",
        "",
        f"SB3 predict / ONNX policy: median {speed_up_median:.1f}x, p99 {speed_up_p99:.1f}x "
        f"(goal >= {GOAL_SPEED_UP:.0f}x: {_verdict(min(speed_up_median, speed_up_p99) >= GOAL_SPEED_UP)})",
        f"SB3 predict / ONNX policy in CPU time: median {cpu_speed_up:.1f}x",
        f"ONNX policy p99 {onnx_row['p99_us']:.1f} µs wall-clock (goal <= {GOAL_P99_US:.0f} µs: "
        f"{_verdict(onnx_row['p99_us'] <= GOAL_P99_US)}), {onnx_row['cpu_p99_us']:.1f} µs CPU time "
        f"({_verdict(onnx_row['cpu_p99_us'] <= GOAL_P99_US)})",
    ]
    text = "\n".join(lines)
    print(text)
    if args.markdown is not None:
        args.markdown.write_text(text + "\n")
