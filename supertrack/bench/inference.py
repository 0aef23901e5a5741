"""``supertrack bench inference``: what one policy call costs, single thread, as an engine would pay it.

For the run's trained network and for a paper-size one (5 x 1024 ELU, random weights, same
character), the whole path from body states to PD targets is timed at batch 1 and batch 64:

- ``torch``: the project's PyTorch code as the gym runs it (``Policy`` + ``joint_targets`` +
  ``pd_targets``), eager, under ``torch.inference_mode``;
- ``ort_fp32``, ``ort_int8``: the exported ONNX file in ONNX Runtime (CPU provider, one intra-op
  thread), inputs and outputs bound to fixed buffers (I/O binding), which is how an engine calls it.
  ``int8``: the MLP's matrix products with int8 weights (per output channel) and dynamically
  quantised activations. ONNX Runtime's CPU provider has no bf16 matrix product: no bf16 variant.

Each figure is the median (and the minimum) over ``repeats`` timed calls after a warm-up, in
microseconds per call and per character (per call / batch). The paper-size targets: batch 1 at
most 500 us, batch 64 at most 60 us per character.
"""

from __future__ import annotations

import statistics
import tempfile
import time
from pathlib import Path

import torch

from supertrack.bench.machine import machine_info
from supertrack.eval.run import Run
from supertrack.export.graph import reference_targets
from supertrack.export.onnx_export import write_policy
from supertrack.export.runtime import OnnxPolicy
from supertrack.learn.networks import NetConfig, Policy
from supertrack.state import BodyState

BATCHES = (1, 64)
PAPER = NetConfig(5, 1024)
TARGET_BATCH1_US = 500.0
TARGET_BATCH64_US_PER_CHARACTER = 60.0


def _cpu_flags() -> list[str]:
    """The CPU features that matter for int8 and bf16 kernels (from /proc/cpuinfo)."""
    want = ("avx2", "avx512f", "avx512_vnni", "avx512_bf16", "amx_tile", "amx_int8", "amx_bf16")
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("flags"):
                    have = set(line.split(":", 1)[1].split())
                    return [w for w in want if w in have]
    except OSError:
        pass
    return []


def _states(run: Run, batch: int, seed: int = 0) -> tuple[BodyState, BodyState]:
    """Plausible inputs: reference frames as S (lightly perturbed) and the next frames as K."""
    g = torch.Generator().manual_seed(seed)
    ref = run.reference
    idx = torch.randint(0, ref.num_frames - 1, (batch,), generator=g)
    kin = ref.state[idx + 1]
    s = ref.state[idx]
    sim = BodyState(s.pos + 0.02 * torch.randn(s.pos.shape, generator=g), s.vel, s.rot, s.ang)
    return sim, kin


def _time(fn, repeats: int, warmup: int = 10) -> tuple[float, float]:
    """Median and minimum microseconds of ``fn()``."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times) * 1e6, min(times) * 1e6


def _paper_policy(run: Run) -> Policy:
    torch.manual_seed(0)
    p = run.models.policy
    c = run.character
    return Policy(c.num_bodies, c.num_joints, PAPER, p.state_norm, p.hinge_axes, p.hinge_mask, p.alpha).eval()


def bench_inference(run: Run, repeats: int = 200, progress=print) -> dict:
    """Time every variant of both networks at both batch sizes; the JSON-ready figures."""
    import onnxruntime as ort

    torch.set_num_threads(1)
    char, tv = run.character, run.config.gym.target_velocity
    nets = {"trained": (run.models.policy.cpu().eval(), run.config.policy.net), "paper": (_paper_policy(run), PAPER)}
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for net_name, (policy, net_cfg) in nets.items():
            sessions = {}
            for precision in ("fp32", "int8"):
                path = Path(tmp) / f"{net_name}_{precision}.onnx"
                write_policy(policy, char, path, precision, tv)
                sessions[f"ort_{precision}"] = OnnxPolicy(path, threads=1)
            for batch in BATCHES:
                sim, kin = _states(run, batch)
                with torch.inference_mode():
                    want_rot, _ = reference_targets(policy, char, sim, kin, tv)
                    med, low = _time(lambda p=policy, s=sim, k=kin: reference_targets(p, char, s, k, tv), repeats)
                rows.append(_row(net_name, net_cfg, "torch", batch, med, low, 0.0))
                for variant, sess in sessions.items():
                    bound = sess.bound(batch)
                    for name, x in zip(("sim", "kin"), (sim, kin), strict=True):
                        for field in ("pos", "vel", "rot", "ang"):
                            bound.inputs[f"{name}_{field}"][:] = getattr(x, field).numpy()
                    bound.run()
                    got = torch.from_numpy(bound.target_rot.copy())
                    err = float(torch.minimum((got - want_rot).abs().amax(-1), (got + want_rot).abs().amax(-1)).max())
                    med, low = _time(bound.run, repeats)
                    rows.append(_row(net_name, net_cfg, variant, batch, med, low, err))
                for r in rows[-3:]:
                    progress(f"  {r['network']:<7} {r['net']:<7} {r['variant']:<8} batch {batch:>2}: "
                             f"{r['us_per_call']:>8.1f} us/call (min {r['us_per_call_min']:.1f}), "
                             f"{r['us_per_character']:>7.1f} us/character, max |target_rot - torch| "
                             f"{r['max_abs_err_vs_torch']:.1e}")
    paper = {(r["variant"], r["batch"]): r for r in rows if r["network"] == "paper"}
    verdict = {v: {"batch1_us": paper[(v, 1)]["us_per_call"],
                   "batch64_us_per_character": paper[(v, 64)]["us_per_character"],
                   "meets_batch1": paper[(v, 1)]["us_per_call"] <= TARGET_BATCH1_US,
                   "meets_batch64": paper[(v, 64)]["us_per_character"] <= TARGET_BATCH64_US_PER_CHARACTER}
               for v in ("torch", "ort_fp32", "ort_int8")}
    return {
        "benchmark": "inference", "run": str(run.path), "iteration": run.iteration, "repeats": repeats,
        "rows": rows, "paper_size": verdict,
        "targets": {"batch1_us": TARGET_BATCH1_US, "batch64_us_per_character": TARGET_BATCH64_US_PER_CHARACTER},
        "bf16": "not available: ONNX Runtime's CPU provider has no bf16 MatMul/Gemm kernel",
        "onnxruntime": ort.__version__, "torch": torch.__version__, "cpu_flags": _cpu_flags(),
        **machine_info(1),
    }


def _row(network: str, cfg: NetConfig, variant: str, batch: int, med: float, low: float, err: float) -> dict:
    return {"network": network, "net": f"{cfg.layers}x{cfg.units}", "variant": variant, "batch": batch,
            "us_per_call": round(med, 1), "us_per_call_min": round(low, 1),
            "us_per_character": round(med / batch, 2), "max_abs_err_vs_torch": err}
