"""Reproduce the paper's Fig. 1 and Fig. 2 (Example 3.3 revisited) with the sound curves.

    python tools/lqr_figures.py [OUT_DIR]          # default docs/figures/

Writes, for the scalar example (paper) and the 2-state oscillator (specs/lqr_oscillator.yaml):

- ``lqr_fig1_<example>.png``: the certified gamma bound against sigma_1 for M = 2,
  sigma_1 + sigma_2 = 2;
- ``lqr_fig2_<example>.png``: the bound against M = 1..10, with the weights behind the
  published Fig. 2 (DESIGN.md) and with searched weights;
- ``lqr_figures.json``: every plotted number.

Each figure shows Theorem 4.4 as printed (PSD and entrywise, the latter being the authors'
code), the published values (scalar Fig. 2), the sound corrected Theorem 4.4, the value
function alone, and gamma*, on the same axes. Bounds that certify nothing are drawn at 1
(the paper caps at 1). It also prints the comparison with the published Fig. 2 values.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from lyapverify.lqr import (
    PUBLISHED_FIG2_VALUES,
    ClosedLoopGrid,
    LMIBank,
    LQRSystemData,
    ValueFunctionMethod,
    gamma_grid,
    gamma_star,
    pick_solver,
    published_fig2_sigmas,
    search_sigma,
)

EXAMPLES = {
    "scalar": ([[2.0]], [[1.0]], [[1.0]], [[1.0]]),
    "oscillator": (
        [[0.84, 0.86], [-0.86, 0.84]],
        [[0.0], [1.0]],
        [[1.0, 0.0], [0.0, 1.0]],
        [[1.0]],
    ),
}


def cap(b: float | None) -> float:
    return 1.0 if b is None else min(1.0, float(b))


class Example:
    def __init__(self, name: str, max_M: int, grid: int = 400):
        self.name = name
        self.sys = LQRSystemData.from_arrays(*EXAMPLES[name])
        self.cache = ClosedLoopGrid(self.sys, gamma_grid(grid))
        self.star = gamma_star(self.sys, self.cache, 1e-10).value
        self.bank = LMIBank(self.sys, pick_solver("auto"))
        self.vf = ValueFunctionMethod(self.cache, max_M, 1e-9)

    def bounds(self, sigma: list[float]) -> dict[str, float | None]:
        vf = self.vf.threshold(sigma, 1e-8).value
        ew = self.bank.published(sigma, "published-elementwise").gamma_bound
        return {
            "published": self.bank.published(sigma).gamma_bound,
            "published_elementwise": ew,
            "sound": self.bank.sound(sigma).gamma_bound,
            "corrected_per_step": self.bank.corrected_per_step(sigma).gamma_bound,
            "value_function": vf,
        }

    def searched(self, M: int, seed: int) -> dict[str, object]:
        def sound_obj(s):
            b = self.bank.sound(s).gamma_bound
            return 2.0 if b is None else b

        kw = {"grid": 41, "samples": 200, "refine": 300}
        s_sound, _, _ = search_sigma(sound_obj, M, rng=np.random.default_rng([seed, M, 1]), **kw)
        s_vf, _, _ = search_sigma(
            self.vf.approx_threshold, M, rng=np.random.default_rng([seed, M, 2]), **kw
        )
        return {
            "sound": self.bank.sound(s_sound).gamma_bound,
            "sound_sigma": s_sound,
            "value_function": self.vf.threshold(s_vf, 1e-8).value,
            "value_function_sigma": s_vf,
        }


STYLE = {
    "published": dict(color="tab:red", ls="-", label="Thm 4.4 as printed (PSD) - unsound"),
    "published_elementwise": dict(
        color="tab:orange", ls="--", label="Thm 4.4 as printed, entrywise (authors' code)"
    ),
    "sound": dict(color="tab:blue", ls="-", lw=2, label="sound: corrected Thm 4.4 (LMI)"),
    "corrected_per_step": dict(color="tab:purple", ls=":", label="minimal per-step fix (>= M=1)"),
    "value_function": dict(color="tab:green", ls="-.", lw=2, label="sound: value function alone"),
}


def _legend(ax) -> None:
    ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.13), ncol=2, frameon=False)


def fig1(ex: Example, out: Path, progress: bool) -> dict:
    from tqdm import tqdm

    s1 = np.linspace(0.0, 2.0, 41)
    rows = [
        ex.bounds([float(a), float(2 - a)])
        for a in tqdm(s1, desc=f"fig1 {ex.name}", disable=not progress)
    ]
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.4))
    for key, st in STYLE.items():
        ax.plot(s1, [cap(r[key]) for r in rows], **st)
    ax.axhline(ex.star, color="k", lw=1, ls=(0, (1, 1)), label=f"exact gamma* = {ex.star:.4f}")
    ax.set_xlabel("sigma_1   (M = 2, sigma_2 = 2 - sigma_1)")
    ax.set_ylabel("certified bound: stable for gamma > value")
    ax.set_ylim(0, 1.05)
    ax.set_title(f"Fig. 1 ({ex.name}): bound vs sigma_1, M = 2")
    _legend(ax)
    ax.grid(alpha=0.3)
    fig.savefig(out / f"lqr_fig1_{ex.name}.png", dpi=100, bbox_inches="tight")
    plt.close(fig)
    return {"sigma_1": s1.tolist(), "bounds": rows}


def fig2(ex: Example, out: Path, progress: bool, seed: int = 0) -> dict:
    from tqdm import tqdm

    Ms = list(range(1, 11))
    fixed = [ex.bounds(s) for s in published_fig2_sigmas()]
    srch = [ex.searched(M, seed) for M in tqdm(Ms, desc=f"fig2 {ex.name}", disable=not progress)]
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.4))
    for key in ("published", "published_elementwise", "sound", "value_function"):
        st = dict(STYLE[key])
        st["label"] = st["label"] + " [paper's weights]"
        ax.plot(Ms, [cap(r[key]) for r in fixed], marker="o", ms=3, **st)
    if ex.name == "scalar":
        ax.plot(Ms, PUBLISHED_FIG2_VALUES, "kx", ms=7, label="published Fig. 2 values")
    ax.plot(
        Ms,
        [cap(r["sound"]) for r in srch],
        color="navy",
        marker="s",
        ms=4,
        lw=2,
        label="sound: corrected Thm 4.4 [searched sigma]",
    )
    ax.plot(
        Ms,
        [cap(r["value_function"]) for r in srch],
        color="darkgreen",
        marker="^",
        ms=4,
        label="sound: value function alone [searched sigma]",
    )
    ax.axhline(ex.star, color="k", lw=1, ls=(0, (1, 1)), label=f"exact gamma* = {ex.star:.4f}")
    ax.set_xlabel("M (horizon of the generalized decrease)")
    ax.set_ylabel("certified bound: stable for gamma > value")
    ax.set_ylim(0, 1.05)
    ax.set_xticks(Ms)
    ax.set_title(f"Fig. 2 ({ex.name}): bound vs M")
    _legend(ax)
    ax.grid(alpha=0.3)
    fig.savefig(out / f"lqr_fig2_{ex.name}.png", dpi=100, bbox_inches="tight")
    plt.close(fig)
    return {"M": Ms, "published_weights": fixed, "searched": srch}


def main(argv: list[str] | None = None) -> int:
    import matplotlib

    matplotlib.use("Agg")
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("out", nargs="?", default="docs/figures", type=Path)
    p.add_argument("--examples", nargs="+", default=list(EXAMPLES), choices=list(EXAMPLES))
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    data: dict[str, object] = {"seed": args.seed}
    for name in args.examples:
        ex = Example(name, max_M=10)
        d1 = fig1(ex, args.out, not args.no_progress)
        d2 = fig2(ex, args.out, not args.no_progress, args.seed)
        data[name] = {"gamma_star": ex.star, "fig1": d1, "fig2": d2}
        if name == "scalar":
            print(f"{name}: published Fig. 2 vs this implementation (published weights)")
            print(
                " M  published  as printed (PSD)  entrywise  sound   value fn  | searched: sound  value fn"
            )
            for M, pub, r, s in zip(
                d2["M"], PUBLISHED_FIG2_VALUES, d2["published_weights"], d2["searched"], strict=True
            ):
                print(
                    f"{M:2d}  {pub:.4f}     {cap(r['published']):.4f}            "
                    f"{cap(r['published_elementwise']):.4f}     {cap(r['sound']):.4f}  "
                    f"{cap(r['value_function']):.4f}    |           {cap(s['sound']):.4f}  "
                    f"{cap(s['value_function']):.4f}"
                )
        else:
            print(f"{name}: gamma* = {ex.star:.4f}")
            print(" M  [paper's weights] as printed  sound   value fn | [searched] sound  value fn")
            for M, r, s in zip(d2["M"], d2["published_weights"], d2["searched"], strict=True):
                print(
                    f"{M:2d}                     {cap(r['published']):.4f}  "
                    f"{cap(r['sound']):.4f}  {cap(r['value_function']):.4f} |"
                    f"            {cap(s['sound']):.4f}  {cap(s['value_function']):.4f}"
                )
    (args.out / "lqr_figures.json").write_text(json.dumps(data, indent=1, default=float) + "\n")
    print(
        f"wrote {args.out}/lqr_fig{{1,2}}_*.png in {time.perf_counter() - t0:.1f} s",
        file=sys.stderr,
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
