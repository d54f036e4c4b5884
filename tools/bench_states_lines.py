#!/usr/bin/env python3
"""``verifier.quadratic_lines`` on the same open boxes: one branch-and-bound step per setting.

    python tools/bench_states_lines.py SPEC [--grow 60] [--boxes 4096] [--repeat 5]
        [--lines graph,states] [--frontier FILE]

Grows a search tree on SPEC (a verify spec with a quadratic V) for ``--grow`` seconds, takes
``--boxes`` of its open float32 and float64 boxes (or those of ``--frontier``, a torch file
``{"rho": r, "boxes": {"float32": {lo, up, lb, scale}, "float64": {...}}}``), and times one
bounding step (IBP, CROWN, exact-V bounds; no splitting, no attack) on the same boxes with
each setting, alternating, median of ``--repeat``. Prints per precision the boxes each proves
(which should agree up to rounding), the boxes bounded on the float64 states graph, and the
time ratios against the first setting. One thread; run it on an idle machine.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def grow(spec_path: Path, seconds: float):
    """``(graph, config, rho, {dtype: Boxes})``: the open boxes after ``seconds`` of BaB."""
    from lyapverify.bab import BaBConfig, BranchAndBound, ConditionGraph
    from lyapverify.problem import problem_from_spec
    from lyapverify.spec import load_spec

    spec = load_spec(spec_path).model
    problem = problem_from_spec(spec, base_dir=spec_path.parent)
    rho = float(spec.rho)
    graph = ConditionGraph(problem, rho)
    cfg = BaBConfig.from_spec(spec.verifier, seed=int(spec.seed))
    bab = BranchAndBound(graph, cfg)
    _, state = bab.run(rho, deadline=time.perf_counter() + seconds, progress=False)
    boxes = {d: q.all() for d, q in state.queues.items() if len(q) > 0}
    return graph, cfg, rho, {d: b for d, b in boxes.items() if b is not None}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("spec", type=Path)
    ap.add_argument("--grow", type=float, default=60.0, help="seconds of search first")
    ap.add_argument("--boxes", type=int, default=4096)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--lines", default="graph,states")
    ap.add_argument("--frontier", type=Path, default=None)
    args = ap.parse_args(argv)
    if args.boxes < 1 or args.repeat < 1:
        ap.error("--boxes and --repeat must be positive")
    import dataclasses

    import torch

    from lyapverify.bab import BaBState, Boxes, BranchAndBound

    torch.set_num_threads(1)
    graph, cfg, rho, open_boxes = grow(args.spec, 0.0 if args.frontier else args.grow)
    if args.frontier is not None:
        d = torch.load(args.frontier, weights_only=False, map_location="cpu")
        rho = float(d["rho"])
        open_boxes = {
            getattr(torch, k): Boxes.from_state(v, getattr(torch, k), graph.device)
            for k, v in d["boxes"].items()
        }
    if not open_boxes:
        print("no open boxes: the search finished (use a shorter --grow or a higher rho)")
        return 1
    settings = [s.strip() for s in args.lines.split(",") if s.strip()]
    offset = graph.rho_graph - rho
    for dtype, boxes in open_boxes.items():
        take = torch.arange(min(args.boxes, len(boxes)))
        batch = boxes.select(take)
        times: dict[str, list[float]] = {s: [] for s in settings}
        counts: dict[str, tuple[int, int]] = {}
        for _ in range(args.repeat):
            for s in settings:
                bab = BranchAndBound(graph, dataclasses.replace(cfg, quadratic_lines=s))
                bab.config = dataclasses.replace(bab.config, attack_interval=0)
                state = BaBState.initial(graph, bab.config)
                b = Boxes(batch.lo.clone(), batch.up.clone(), batch.lb.clone(), batch.scale.clone())
                t0 = time.perf_counter()
                out = bab._step(state, b, dtype, rho, offset)
                times[s].append(time.perf_counter() - t0)
                proven = sum(len(x) for x in out.leaves[dtype])
                counts[s] = (proven, int(state.stats.get("quadratic_float64", 0)))
        base = statistics.median(times[settings[0]])
        print(f"{str(dtype).replace('torch.', '')} boxes ({len(batch)} at rho {rho}):")
        for s in settings:
            t = statistics.median(times[s])
            proven, f64 = counts[s]
            print(
                f"  {s:8s} proven {proven:6d}  float64 states {f64:6d}  {t:7.3f} s"
                f"  ({t / base:.2f}x {settings[0]})"
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
