"""Neural-field throughput: samples/s for forward + backward with the eikonal term.

    python benchmarks/bench_field_throughput.py                 # default preset, CPU or CUDA
    python benchmarks/bench_field_throughput.py --preset gpu --device cuda

One "sample" is one point through the SDF MLP, its spatial gradient, the colour MLP
and the backward of an L1 colour + SDF + eikonal loss (no optimizer step), at the
preset's samples_per_step with all levels active. Variants:

- hand (eager): the fast path (hash grid with hand-written backward, hand gradient);
- hand (compiled): the same under torch.compile;
- double backward, 1-D gather: autograd gradient (create_graph) through index_select;
- double backward, naive gather: the same with advanced indexing (index_put_ backward).

So "naive vs 1-D" isolates the gather, "double backward vs hand" the gradient and
"compiled vs eager" torch.compile. Writes benchmarks/results/field_throughput.json.
Target: >= 100k samples/s on this CPU (2 threads) at the default preset.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from pipeline.field.config import PRESETS  # noqa: E402
from pipeline.field.model import NeuSField  # noqa: E402
from pipeline.io.atomic import write_json  # noqa: E402


def make_step(model: NeuSField, variant: str):
    def fields(x, d):
        if variant.startswith("hand"):
            return model(x, d)
        gather = "naive" if variant.endswith("naive") else "1d"
        sdf, grad, geo = model.sdf_grad_autograd(x, gather)
        return sdf, grad, model.color(x, grad, d, geo)

    def loss_of(x, d, target):
        sdf, grad, rgb = fields(x, d)
        eik = ((grad.norm(dim=-1) - 1.0) ** 2).mean()
        return (rgb - target).abs().mean() + 0.1 * eik + 1e-3 * sdf.abs().mean()

    fn = torch.compile(loss_of, dynamic=False) if variant == "hand_compiled" else loss_of

    def step(x, d, target):
        model.zero_grad(set_to_none=True)
        loss = fn(x, d, target)
        loss.backward()
        return loss

    return step


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()


def bench_all(variants: list[str], preset: str, n: int, iters: int, device) -> list[dict]:
    """Time the variants interleaved (round robin), so a neighbour's load spike hits all."""
    x = (torch.rand(n, 3, device=device) * 2 - 1) * 0.7
    d = torch.nn.functional.normalize(torch.randn(n, 3, device=device), dim=-1)
    target = torch.rand(n, 3, device=device)
    steps, out = {}, {}
    for v in variants:
        torch.manual_seed(0)
        model = NeuSField(PRESETS[preset]).to(device)
        steps[v] = make_step(model, v)
        try:
            t0 = time.perf_counter()
            steps[v](x, d, target)  # warm-up (compiles when compiled)
            sync(device)
            first = round(time.perf_counter() - t0, 2)
            out[v] = {"variant": v, "samples": n, "first_step_s": first, "wall": [], "cpu": []}
            steps[v](x, d, target)
        except Exception as err:  # noqa: BLE001 - a variant that cannot run is reported
            out[v] = {"variant": v, "error": f"{type(err).__name__}: {err}"[:500]}
    ok = [v for v in variants if "error" not in out[v]]
    for _ in range(iters):
        for v in ok:
            sync(device)
            t, c = time.perf_counter(), time.process_time()
            steps[v](x, d, target)
            sync(device)
            out[v]["wall"].append(time.perf_counter() - t)
            out[v]["cpu"].append(time.process_time() - c)
    for v in ok:
        r = out[v]
        wall, cpu = r.pop("wall"), r.pop("cpu")
        # CPU seconds over the threads used: the wall time idle cores would give (the
        # machine is shared; wall time then also measures the neighbours)
        cpu_best = min(cpu) / torch.get_num_threads()
        r.update({
            "median_step_s": round(statistics.median(wall), 4), "best_step_s": round(min(wall), 4),
            "samples_per_s": round(n / statistics.median(wall)),
            "best_samples_per_s": round(n / min(wall)),
            "best_cpu_step_s_per_thread": round(cpu_best, 4),
            "samples_per_cpu_s_per_thread": round(n / cpu_best) if device.type == "cpu" else None,
        })  # fmt: skip
    return [out[v] for v in variants]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--preset", default="default", choices=sorted(PRESETS))
    p.add_argument("--device", default="auto", choices=["auto", "cpu", "cuda"])
    p.add_argument("--samples", type=int, default=None, help="default: preset's samples_per_step")
    p.add_argument("--iters", type=int, default=5)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--no-compile", action="store_true", help="skip the compiled variant")
    p.add_argument("--variants", nargs="*", default=None)
    p.add_argument("--out", type=Path, default=REPO / "benchmarks/results/field_throughput.json")
    args = p.parse_args(argv)
    dev = args.device if args.device != "auto" else ("cuda" if torch.cuda.is_available() else "cpu")
    device = torch.device(dev)
    torch.set_num_threads(args.threads)
    torch.set_flush_denormal(True)  # as train_field does
    n = args.samples or PRESETS[args.preset].samples_per_step
    variants = args.variants or ["hand", "hand_compiled", "double_backward_1d",
                                 "double_backward_naive"]  # fmt: skip
    if args.no_compile:
        variants = [v for v in variants if v != "hand_compiled"]
    load0 = list(os.getloadavg())
    results = bench_all(variants, args.preset, n, args.iters, device)
    for r in results:
        print(r, flush=True)
    key = "best_samples_per_s"
    by = {r["variant"]: r.get(key) for r in results}

    def ratio(a: str, b: str) -> float | None:
        return round(by[a] / by[b], 2) if by.get(a) and by.get(b) else None

    report = {
        "preset": args.preset, "device": str(device), "threads": torch.get_num_threads(),
        "torch": torch.__version__, "samples_per_step": n, "iters": args.iters,
        "machine": {"cpus": os.cpu_count(), "load_avg_before": load0,
                    "load_avg_after": list(os.getloadavg())},
        "note": "load_avg well above the thread count means a shared, contended machine: "
                "the numbers are then pessimistic",
        "results": results,
        "speedups_from": key,
        "speedups": {
            "1d_gather_vs_naive": ratio("double_backward_1d", "double_backward_naive"),
            "hand_vs_double_backward": ratio("hand", "double_backward_1d"),
            "compiled_vs_eager": ratio("hand_compiled", "hand"),
        },
        "target_samples_per_s": 100_000,
    }  # fmt: skip
    write_json(args.out, report)
    print(report["speedups"])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
