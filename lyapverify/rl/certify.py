"""The ``rl-certify`` task (paper §5): certificate for a fixed RL policy, Tables 1–2, Figs. 3–5.

``run(spec, ctx)``:

1. builds the system (``env``) and loads the policy π with its value function J;
2. estimates the practical equilibrium from a rollout that starts at the upright state;
3. recipe ``paper`` (default): samples ``train.n_train`` states outside the δ-ball, rolls π out M steps
   from each (batched, once) and records J along the rollouts; recipe ``robust``:
   fresh draws every ``resample_every`` epochs, a margin, and mined hard states
   (:class:`lyapverify.rl.certificate.TrainConfig`), all from the training seed;
4. trains φ and σ (eq:training_loss) for M and for the one-step baseline (``baseline_M``),
   or loads them (``certificate:``); checkpoints in the artifact folder (``--resume``);
5. evaluates F on ``n_test`` fresh states outside the δ-ball (Table 1: ``satisfied_fraction``)
   and the step-weight concentration (Table 2: ``weight_bins``, over the first 10,000);
6. draws Figures 3–5 and exports ``policy.onnx``, ``certificate.onnx``, ``weights.onnx``
   (each checked against onnxruntime).

``status`` (:func:`job_status`) names what was shown, in words that keep a sampled check
apart from a proof:

- without ``formal:``, the paper's sampled check: ``holds_on_samples`` (exit 0) when F ≤ 0
  at every sampled test state, which is not a proof; else ``unknown`` (exit 3);
- with ``formal:``, the proof's outcome (:mod:`lyapverify.rl.formal`): ``verified`` (exit 0,
  F ≤ 0 proven on all of X minus the excluded box), ``falsified`` (exit 1, a float64-confirmed
  state with F > 0) or ``unknown`` (exit 3).

The report's ``claim`` says the same in a sentence.
"""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from lyapverify.errors import ModelError, SpecError
from lyapverify.report import format_table
from lyapverify.rl import policies
from lyapverify.rl.certificate import (
    Certificate,
    Rollouts,
    StateSampler,
    StepWeights,
    TrainConfig,
    collect_rollouts,
    estimate_equilibrium,
    observe,
    residual_batched,
    sample_states,
    satisfied_fraction,
    train_certificate,
    weight_bins,
)
from lyapverify.rl.train import SUCCESS, rollout_states, success_rate
from lyapverify.spec.rl import RLCertifySpec
from lyapverify.systems import get_system
from lyapverify.systems.base import System
from lyapverify.tasks import RunContext, TaskResult

N_BINS_STATES = 10_000  # Table 2 averages over this many test states
SAMPLED_PASS = "holds_on_samples"  # the sampled check passed: never a proof's word


def job_status(main: dict[str, Any], n_test: int, formal: dict[str, Any] | None) -> tuple[str, str]:
    """``(status, claim)`` of an rl-certify report from the sampled check ``main``
    (``satisfied_fraction``, ``violations``) and the ``formal`` section (None: not run)."""
    sampled = (
        f"F <= 0 at every one of the {n_test} sampled test states outside the delta-ball"
        if main["satisfied_fraction"] == 1.0
        else f"F > 0 at {main['violations']} of the {n_test} sampled test states"
    )
    if formal is None:
        status = SAMPLED_PASS if main["satisfied_fraction"] == 1.0 else "unknown"
        return status, f"sampled check (paper §5), not a proof: {sampled}"
    status = formal["status"]
    if status == "verified":
        claim = "formal proof: F <= 0 on all of X minus the excluded box (formal.claim)"
    elif status == "falsified":
        claim = (
            f"falsified: F > 0 at {formal['n_counterexamples']} float64-confirmed states "
            "(formal.counterexamples)"
        )
    else:
        claim = (
            f"undecided: the formal proof covers {100 * formal['proven_fraction_of_region']:.2f}% "
            "of X minus the excluded box, and found no counterexample"
        )
    return status, f"{claim}; the sampled check (not a proof): {sampled}"


# -- loading -----------------------------------------------------------------------------
def load_policy(spec: RLCertifySpec, system: System) -> policies.Policy:
    """π and J from the spec; checks the observation size against the environment."""
    ps = spec.policy
    low, high = system.u_lower.tolist(), system.u_upper.tolist()
    if ps.algo in ("ppo", "sac"):
        pol = policies.from_sb3(ps.file, ps.algo)
        where = str(ps.file)
    elif ps.algo == "onnx":
        pol = policies.from_onnx(ps.policy, ps.value, low, high)
        where = str(ps.policy)
    else:
        pol = policies.from_factory(ps.factory, where="policy.factory")
        where = f"policy.factory {ps.factory}"
    d = system.obs_dim
    if pol.obs_dim != d:
        raise ModelError(
            f"policy takes observations of size {pol.obs_dim}, but env {spec.env!r} gives size {d} "
            f"({', '.join(system.obs_names)})",
            where=where,
        )
    if pol.act_dim != system.m:
        raise ModelError(
            f"policy gives {pol.act_dim} actions, env {spec.env!r} takes {system.m}", where=where
        )
    # check the value function's output shape on one observation
    with torch.no_grad():
        probe = observe(system, system.x_eq.reshape(1, -1).float().cpu())
        try:
            J = pol.J(probe)
            a = pol.act(probe)
        except Exception as err:  # a user's callable or ONNX file that does not run
            raise ModelError(
                f"policy/value does not run on a [1, {d}] observation: {policies._one_line(err)}",
                where=where,
            ) from None
    if tuple(J.shape) != (1, 1) or tuple(a.shape) != (1, system.m):
        raise ModelError(
            f"value must give [B, 1] and policy [B, {system.m}]; got {tuple(J.shape)} and {tuple(a.shape)}",
            where=where,
        )
    return pol


def _build(obs_dim: int, M: int, value, obs_eq, J_eq, spec: RLCertifySpec, seed: int):
    torch.manual_seed(seed)
    cert = Certificate(value, obs_eq, J_eq, spec.beta, spec.train.width, spec.train.depth)
    sigma = StepWeights(obs_dim, M, spec.train.width, spec.train.depth)
    return cert, sigma


def _save_certificate(
    path: Path, parts: dict[int, tuple[Certificate, StepWeights]], meta: dict[str, Any]
) -> None:
    blob = dict(meta)
    blob["certificates"] = {
        int(M): {"phi": c.phi.state_dict(), "sigma": s.state_dict()} for M, (c, s) in parts.items()
    }
    torch.save(blob, path)


def _load_certificate(path: Path, Ms: list[int], spec: RLCertifySpec) -> dict[str, Any]:
    try:
        blob = torch.load(path, map_location="cpu", weights_only=False)
        stored = blob["certificates"]
    except Exception as err:
        raise ModelError(
            f"cannot load certificate: {policies._one_line(err)}", where=str(path)
        ) from None
    for M in Ms:
        if M not in stored:
            raise SpecError(
                f"stored certificate has M in {sorted(stored)}, spec asks for M={M}",
                where="certificate",
            )
    for key in ("beta", "width", "depth", "env"):
        want = getattr(spec, key, None) if key in ("beta", "env") else getattr(spec.train, key)
        if key in blob and blob[key] != want:
            raise SpecError(
                f"stored certificate has {key}={blob[key]!r}, spec has {want!r}",
                where="certificate",
            )
    return blob


# -- evaluation -----------------------------------------------------------------------
@torch.no_grad()
def evaluate(
    system, policy, cert, sigma, x0: torch.Tensor, M: int, alpha: float, chunk: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """F at ``x0 [N, n]`` (``[N]``) and σ at the first ``N_BINS_STATES`` states (``[k, M]``)."""
    Fs, sig = [], []
    for s in range(0, x0.shape[0], chunk):
        data = collect_rollouts(system, policy, x0[s : s + chunk], M)
        Fs.append(residual_batched(data, cert, sigma, alpha))
        if s < N_BINS_STATES:
            sig.append(sigma(data.obs[: N_BINS_STATES - s, 0]))
    return torch.cat(Fs), torch.cat(sig)


@torch.no_grad()
def _V_of_states(system, policy, cert, x: torch.Tensor) -> torch.Tensor:
    obs = observe(system, x)
    return cert.from_J(obs, policy.J(obs.float()).to(obs.dtype)).squeeze(-1)


# -- figures -----------------------------------------------------------------------------
def _slices(spec: RLCertifySpec) -> list[tuple[int, int]]:
    return [(0, 1)] if spec.env == "pendulum" else [(1, 3), (0, 1), (0, 2)]


@torch.no_grad()
def _grid(system, pair, n=121, dtype=torch.float32):
    lo, hi = system.domain_lower.cpu(), system.domain_upper.cpu()
    i, j = pair
    a = torch.linspace(float(lo[i]), float(hi[i]), n, dtype=dtype)
    b = torch.linspace(float(lo[j]), float(hi[j]), n, dtype=dtype)
    A, Bg = torch.meshgrid(a, b, indexing="xy")
    x = torch.zeros(A.numel(), lo.shape[0], dtype=dtype)
    x[:, i], x[:, j] = A.reshape(-1), Bg.reshape(-1)
    return a, b, x


@torch.no_grad()
def make_figures(
    out: Path, spec, system, policy, cert, sigma, x_eq, M, alpha, seed, device, dtype
) -> dict[str, str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = system.state_names
    files: dict[str, str] = {}
    # Figure 3: V along trajectories
    g = torch.Generator().manual_seed(seed + 3)
    x0 = sample_states(system, spec.trajectories, spec.delta, g, dtype).to(device)
    if spec.env == "pendulum":
        x0[0] = torch.tensor([math.pi - 1e-3, 0.0], dtype=dtype)  # hanging down
    else:
        x0[0] = torch.tensor([0.0, math.pi - 1e-3, 0.0, 0.0], dtype=dtype)
    steps = 200 if spec.env == "pendulum" else 150
    traj = rollout_states(system, policy, x0, steps)
    V = (
        _V_of_states(system, policy, cert, traj.reshape(-1, traj.shape[-1]))
        .reshape(traj.shape[0], -1)
        .cpu()
    )
    fig, ax = plt.subplots(figsize=(5, 3.6))
    for k in range(V.shape[0]):
        lab = ", ".join(f"{names[i]}={float(x0[k, i]):.2f}" for i in range(x0.shape[1]))
        ax.plot(V[k].numpy(), lw=1.2, label=lab)
    ax.set_yscale("log")
    ax.set_xlabel("step k")
    ax.set_ylabel("V(x_k)")
    ax.set_title(f"Generalized Lyapunov function along trajectories (M={M})", fontsize=9)
    ax.legend(fontsize=6)
    fig.tight_layout()
    p = out / "fig3_V_trajectories.png"
    fig.savefig(p, dpi=130)
    plt.close(fig)
    files["fig3"] = str(p)
    # Figures 4 and 5: V and F over the state space (slices)
    pairs = _slices(spec)
    figV, axV = plt.subplots(1, len(pairs), figsize=(4.6 * len(pairs), 3.8), squeeze=False)
    figF, axF = plt.subplots(1, len(pairs), figsize=(4.6 * len(pairs), 3.8), squeeze=False)
    for k, pair in enumerate(pairs):
        a, b, xg = _grid(system, pair, n=spec.figure_grid, dtype=dtype)
        xg = xg.to(device)
        Vg = _V_of_states(system, policy, cert, xg).reshape(len(b), len(a)).cpu().numpy()
        data = collect_rollouts(system, policy, xg, M)
        Fg = residual_batched(data, cert, sigma, alpha).reshape(len(b), len(a)).cpu().numpy()
        ext = [float(a[0]), float(a[-1]), float(b[0]), float(b[-1])]
        im = axV[0, k].imshow(Vg, origin="lower", extent=ext, aspect="auto", cmap="viridis")
        figV.colorbar(im, ax=axV[0, k])
        lim = max(float(np.abs(Fg).max()), 1e-12)
        im = axF[0, k].imshow(
            Fg, origin="lower", extent=ext, aspect="auto", cmap="RdBu_r", vmin=-lim, vmax=lim
        )
        figF.colorbar(im, ax=axF[0, k])
        if (Fg > 0).any():
            axF[0, k].contour(
                np.asarray(a),
                np.asarray(b),
                (Fg > 0).astype(float),
                levels=[0.5],
                colors="k",
                linewidths=0.8,
            )
        for ax in (axV[0, k], axF[0, k]):
            ax.set_xlabel(names[pair[0]])
            ax.set_ylabel(names[pair[1]])
            ax.add_patch(
                matplotlib.patches.Circle((0, 0), spec.delta, fill=False, color="w", lw=0.8)
            )
            ax.plot([float(x_eq[pair[0]])], [float(x_eq[pair[1]])], "w+", ms=6)
        others = [names[i] for i in range(len(names)) if i not in pair]
        suffix = f" ({', '.join(others)} = 0)" if others else ""
        axV[0, k].set_title("V" + suffix, fontsize=9)
        axF[0, k].set_title(f"F (M={M}; >0 outlined){suffix}", fontsize=9)
    for fig, name, key in (
        (figV, "fig4_V_state_space.png", "fig4"),
        (figF, "fig5_F_state_space.png", "fig5"),
    ):
        fig.tight_layout()
        fig.savefig(out / name, dpi=130)
        plt.close(fig)
        files[key] = str(out / name)
    return files


# -- exports ------------------------------------------------------------------------------
def _merge_value_onnx(value_path: Path, head_model, out: Path) -> None:
    """certificate.onnx for an ONNX value: value.onnx (obs -> J) feeding head (obs, J) -> V."""
    import onnx
    from onnx import compose

    value = onnx.load(str(value_path))
    value = compose.add_prefix(value, prefix="value_")
    v_in, v_out = value.graph.input[0].name, value.graph.output[0].name
    # align opsets: keep the head's default-domain version when it is newer
    merged = compose.merge_models(
        value,
        head_model,
        io_map=[(v_out, "J")],
        outputs=["V"],
    )
    # the head's own obs input stays; feed value's obs from it with an Identity
    ident = onnx.helper.make_node("Identity", ["obs"], [v_in], name="obs_to_value")
    nodes = [ident, *merged.graph.node]
    del merged.graph.node[:]
    merged.graph.node.extend(nodes)
    keep = [i for i in merged.graph.input if i.name != v_in]
    del merged.graph.input[:]
    merged.graph.input.extend(keep)
    onnx.checker.check_model(merged)
    onnx.save(merged, str(out))


class _Head(torch.nn.Module):
    def __init__(self, cert: Certificate):
        super().__init__()
        self.cert = cert

    def forward(self, obs, J):
        return self.cert.from_J(obs, J)


def export_all(
    out: Path, spec, system, policy, cert, sigma, samples: torch.Tensor
) -> dict[str, Any]:
    """policy.onnx, certificate.onnx, weights.onnx in ``out``; each checked with onnxruntime."""
    from lyapverify.export import check_onnx, to_onnx

    res: dict[str, Any] = {}
    samples = samples.float().cpu()
    example = samples[:4]

    def one(name, module, inputs=("obs",), output="y", example_args=None):
        path = out / name
        to_onnx(
            module,
            example_args if example_args is not None else example,
            path,
            input_names=list(inputs),
            output_names=[output],
        )
        chk = check_onnx(
            path,
            module,
            samples if example_args is None else tuple(example_args),
            atol=1e-4,
            rtol=1e-4,
        )
        res[name] = {"file": str(path), "check": chk}

    cpu_cert = cert.float().cpu()
    cpu_sigma = sigma.float().cpu()
    if policy.exportable:
        one("policy.onnx", policy.actor.cpu(), output="action")
        one("certificate.onnx", cpu_cert, output="V")
    else:
        res["policy.onnx"] = None
        kind = policy.source.get("kind")
        if kind == "onnx":
            import shutil

            # the user's ONNX policy is already a file; the clip of the bounds is ours
            shutil.copyfile(policy.source["policy"], out / "policy.onnx")
            res["policy.onnx"] = {
                "file": str(out / "policy.onnx"),
                "note": "the given ONNX policy, unclipped",
            }
            head = _Head(cpu_cert)
            J = policy.J(samples).float()
            head_model = to_onnx(
                head, (example, J[:4]), input_names=["obs", "J"], output_names=["V"]
            )
            path = out / "certificate.onnx"
            try:
                _merge_value_onnx(Path(policy.source["value"]), head_model, path)

                class _Full(torch.nn.Module):
                    def forward(self, obs):
                        return cpu_cert.from_J(obs, policy.J(obs).float())

                res["certificate.onnx"] = {
                    "file": str(path),
                    "check": check_onnx(path, _Full(), samples),
                }
            except Exception as err:  # noqa: BLE001 - reported, the run goes on
                res["certificate.onnx"] = {
                    "file": None,
                    "reason": f"could not merge value.onnx: {policies._one_line(err)}",
                }
        else:
            res["certificate.onnx"] = {
                "file": None,
                "reason": "the value function is a Python callable (not exportable)",
            }
    one("weights.onnx", cpu_sigma, output="sigma")
    return res


# -- the runner ----------------------------------------------------------------------------
def run(spec: RLCertifySpec, ctx: RunContext) -> TaskResult:
    threads = torch.get_num_threads()
    if spec.threads is not None:
        torch.set_num_threads(spec.threads)
    try:
        return _run(spec, ctx)
    finally:
        torch.set_num_threads(threads)


def _equilibrium(spec: RLCertifySpec, system, policy, blob, dtype, device):
    """``(x_eq [n], obs_eq [d], J_eq, info)``: estimated from a rollout of the policy
    (:func:`estimate_equilibrium`), or, for a stored certificate, the point it was trained
    at (its V is built on that ``obs_eq`` and ``J_eq``; no rollout needed)."""
    if blob is not None and "x_eq" in blob:
        x_eq = torch.as_tensor(blob["x_eq"], dtype=dtype, device=device)
        info: dict[str, Any] = {"x_eq": x_eq.tolist(), "loaded_from": str(spec.certificate)}
    else:
        x_eq, info = estimate_equilibrium(
            system, policy, spec.equilibrium.steps, spec.equilibrium.tail
        )
    info["inside_delta_ball"] = bool(float(x_eq.norm()) < spec.delta) if spec.delta > 0 else False
    if blob is not None:
        obs_eq = torch.as_tensor(blob["obs_eq"], dtype=dtype, device=device)
        return x_eq, obs_eq, float(blob["J_eq"]), info
    obs_eq = observe(system, x_eq.reshape(1, -1))[0]
    J_eq = float(policy.J(obs_eq.reshape(1, -1).float()).reshape(()))
    return x_eq, obs_eq, J_eq, info


def _run(spec: RLCertifySpec, ctx: RunContext) -> TaskResult:
    t_start = time.perf_counter()
    seed = spec.seed if ctx.seed is None else int(ctx.seed)
    device = torch.device(ctx.device)
    dtype = torch.float64 if spec.dtype == "float64" else torch.float32
    out = ctx.artifact_dir()
    system = get_system(spec.system_name, spec.system_params).to(device=device, dtype=dtype)
    policy = load_policy(spec, system).to(device)
    if spec.formal is not None and not policy.exportable:
        raise SpecError(
            "needs a torch policy and value (algo ppo or sac): the proof bounds their networks "
            "inside the graph",
            where="formal",
        )

    # π and J run in float32 on their own device; states keep the spec's dtype
    Ms = [spec.M] + (
        [spec.baseline_M] if spec.baseline_M is not None and spec.baseline_M != spec.M else []
    )
    blob = _load_certificate(spec.certificate, Ms, spec) if spec.certificate is not None else None

    # 1. the practical equilibrium (rollout from the upright state itself), or the stored one
    x_eq, obs_eq, J_eq, eq_info = _equilibrium(spec, system, policy, blob, dtype, device)

    # 2. training data: rollouts of max(M) steps; the M=1 data is their first step
    timing: dict[str, float] = {}
    parts: dict[int, tuple[Certificate, StepWeights]] = {}
    trains: dict[int, dict[str, Any]] = {}
    robust = spec.train.recipe == "robust"
    if blob is None and not robust:  # paper: one fixed draw, rollouts of max(M) steps
        t0 = time.perf_counter()
        g = torch.Generator().manual_seed(seed)
        x_train = sample_states(system, spec.train.n_train, spec.delta, g, dtype).to(device)
        full = collect_rollouts(system, policy, x_train, max(Ms), chunk=spec.test_chunk)
        timing["train_rollouts_s"] = time.perf_counter() - t0
    for k, M in enumerate(Ms):
        cert, sigma = _build(system.obs_dim, M, None, obs_eq, J_eq, spec, seed + 101 * (k + 1))
        cert, sigma = cert.to(device=device, dtype=dtype), sigma.to(device=device, dtype=dtype)
        cert.value = policy.value  # attached after .to(): J stays float32 (shared with π)
        if blob is not None:
            cert.phi.load_state_dict(blob["certificates"][M]["phi"])
            sigma.load_state_dict(blob["certificates"][M]["sigma"])
            trains[M] = {"loaded": str(spec.certificate), "recipe": blob.get("recipe")}
        else:
            t = spec.train
            cfg = TrainConfig(
                alpha=spec.alpha,
                epochs=t.epochs,
                batch_size=t.batch_size,
                lr=t.lr,
                plateau_factor=t.plateau_factor,
                plateau_patience=t.plateau_patience,
                grad_clip=t.grad_clip,
                checkpoint_every=t.checkpoint_every,
                recipe=t.recipe,
                n_train=t.n_train,
                margin=t.margin,
                resample_every=t.resample_every,
                mine_every=t.mine_every,
                mine_pool=t.mine_pool,
                mine_keep=t.mine_keep,
                mine_local=t.mine_local,
                mine_local_scale=t.mine_local_scale,
            )
            data = None if robust else Rollouts(full.obs[:, : M + 1], full.J[:, : M + 1], full.x0)
            r = train_certificate(
                cert,
                sigma,
                data,
                cfg,
                sampler=StateSampler(system, policy, M, spec.delta, dtype, device, spec.test_chunk)
                if robust
                else None,
                seed=seed + k,
                progress=ctx.progress,
                checkpoint=out / f"checkpoint_M{M}.pt",
                resume=ctx.resume,
                desc=f"certificate M={M}",
            )
            trains[M] = {
                "recipe": t.recipe,
                "train_s": r.train_s,
                "epochs": r.epochs_done,
                "resumed_from_epoch": r.resumed_from,
                "final_loss": r.history[-1] if r.history else None,
                "n_train": t.n_train,
            }
            if robust:
                trains[M].update(
                    margin=t.margin,
                    train_alpha=cfg.train_alpha,
                    resample_every=t.resample_every,
                    mine_every=t.mine_every,
                    mine_pool=t.mine_pool,
                    mine_keep=t.mine_keep,
                    mine_local=t.mine_local,
                    mine_local_scale=t.mine_local_scale,
                    states_seen=t.n_train * len(range(0, t.epochs, t.resample_every))
                    + t.mine_pool * len(r.mining),
                    mining_last=r.mining[-1] if r.mining else None,
                    mining=r.mining,
                )
        cert.eval()
        sigma.eval()
        parts[M] = (cert, sigma)

    meta = {
        "env": spec.env,
        "alpha": spec.alpha,
        "beta": spec.beta,
        "delta": spec.delta,
        "width": spec.train.width,
        "depth": spec.train.depth,
        "x_eq": x_eq.tolist(),
        "obs_eq": obs_eq.tolist(),
        "J_eq": J_eq,
        "policy": policy.source,
        "seed": seed,
        "recipe": spec.train.recipe if blob is None else blob.get("recipe"),
        "margin": (spec.train.margin if robust else 0.0) if blob is None else blob.get("margin"),
    }
    cert_file = out / "certificate.pt"
    _save_certificate(cert_file, parts, meta)

    # 3. Table 1 and Table 2 on fresh test states
    t0 = time.perf_counter()
    g = torch.Generator().manual_seed(seed + 1)
    x_test = sample_states(system, spec.n_test, spec.delta, g, dtype).to(device)
    results: dict[int, dict[str, Any]] = {}
    for M, (cert, sigma) in parts.items():
        F, sig = evaluate(system, policy, cert, sigma, x_test, M, spec.alpha, spec.test_chunk)
        viol = F > 0
        worst = int(torch.argmax(F))
        results[M] = {
            "satisfied_fraction": satisfied_fraction(F),
            "violations": int(viol.sum()),
            "max_F": float(F.max()),
            "worst_state": x_test[worst].tolist(),
            "weight_bins": weight_bins(sig),
        }
    timing["eval_s"] = time.perf_counter() - t0
    success = success_rate(system, policy, SUCCESS[spec.env], n=100, seed=seed + 7)

    # 4. figures and exports (for the main M)
    cert, sigma = parts[spec.M]
    figures = {}
    if spec.figures:
        t0 = time.perf_counter()
        figures = make_figures(
            out, spec, system, policy, cert, sigma, x_eq, spec.M, spec.alpha, seed, device, dtype
        )
        timing["figures_s"] = time.perf_counter() - t0
    exports: dict[str, Any] = {}
    if spec.exports:
        gx = torch.Generator().manual_seed(seed + 5)
        xs = sample_states(system, 2048, spec.delta, gx, dtype)
        exports = export_all(
            out, spec, system.cpu(), policy, cert, sigma, observe(system, xs.to(device)).cpu()
        )
        system.to(device)
    formal = None
    if spec.formal is not None:
        from lyapverify.rl.formal import formal_report

        t0 = time.perf_counter()
        formal = formal_report(
            spec.formal,
            system,
            policy,
            cert.float().cpu(),
            sigma.float().cpu(),
            spec.alpha,
            spec.delta,
            out,
            seed=seed,
            progress=ctx.progress,
        )
        system.to(device)
        timing["formal_s"] = time.perf_counter() - t0
    main = results[spec.M]
    base = results.get(spec.baseline_M) if spec.baseline_M is not None else None
    status, claim = job_status(main, spec.n_test, formal)
    report = {
        "status": status,
        "claim": claim,
        "env": spec.env,
        "recipe": meta["recipe"],
        "train_margin": meta["margin"],
        "dynamics": system.describe(),
        "observation": list(system.obs_names),
        "certificate_input": "observation (V, sigma and J all take obs)",
        "satisfied_fraction": main["satisfied_fraction"],
        "n_test": spec.n_test,
        "M": spec.M,
        "alpha": spec.alpha,
        "beta": spec.beta,
        "delta": spec.delta,
        "delta_ball": "||wrap(x) - 0|| < delta in state coordinates ("
        + ", ".join(system.state_names)
        + ")",
        "weight_bins": main["weight_bins"],
        "violations": main["violations"],
        "max_F": main["max_F"],
        "worst_state": main["worst_state"],
        "baseline": (
            {
                "M": spec.baseline_M,
                **{k: v for k, v in base.items()},
                "train": trains.get(spec.baseline_M),
            }
            if base is not None
            else None
        ),
        "baseline_satisfied_fraction": base["satisfied_fraction"] if base is not None else None,
        "equilibrium": eq_info,
        "policy": {**policy.source, "success": success},
        "policy_success_rate": success["success_rate"],
        "train": trains.get(spec.M),
        "certificate_file": str(cert_file),
        "figures": figures,
        "exports": exports,
        "formal": formal,
        "seed": seed,
        "device": str(device),
        "dtype": spec.dtype,
        "timing": {
            **timing,
            "train_s": (trains.get(spec.M) or {}).get("train_s"),
            "baseline_train_s": (trains.get(spec.baseline_M) or {}).get("train_s")
            if base is not None
            else None,
            "run_s": time.perf_counter() - t_start,
        },
    }
    rows = []
    for M, r in results.items():
        rows.append(
            [
                spec.env,
                policy.source.get("algo", policy.source.get("kind")),
                M,
                spec.n_test,
                f"{100 * r['satisfied_fraction']:.2f}%",
                " ".join(f"{100 * b:.1f}" for b in r["weight_bins"]),
            ]
        )
    table = format_table(
        rows, ["env", "policy", "M", "N_test", "% F<=0", "weight % per 20% of horizon"]
    )
    return TaskResult(report=report, table=f"{table}\n{claim}")
