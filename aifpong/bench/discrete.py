"""Discrete-engine benchmark: ours (numpy) against pymdp 1.x (JAX, float64, jitted and warm).

Two models, as issue #4 names them:

- ``2f``: 2 factors of 10 states (100 joint states), 3 modalities, 10 x 5 controls, 50
  policies of one step;
- ``3f``: 3 factors of 20 states, 4 modalities (one on all three factors, others on pairs
  and singles), 5 x 5 x 5 controls, 125 policies of one step.

Keys (microseconds per call, best of interleaved rounds): ``discrete_infer_us_<m>`` and
``discrete_efe_us_<m>`` (state inference with 16 fixed-point iterations; G of all policies
plus the policy posterior), ``pymdp_infer_us_<m>``, ``pymdp_efe_us_<m>`` (the same calls,
``run_factorized_fpi`` and ``update_posterior_policies``, each under ``jax.jit``), and
``discrete_speedup_<m>`` = pymdp / ours for inference plus EFE. The headline keys without a
suffix are the 3-factor model's (the larger one). Without the ``peers`` extra (pymdp and
JAX) only ours are timed, and ``pymdp`` says how to install it.

``discrete_sizes`` sweeps model sizes from one factor of 3 states to the 3-factor model
(:data:`SMALL_SIZES`, then "2f" and "3f"): one row per model, {states (per factor), factors,
policies, horizon, ours_us, pymdp_us}, microseconds of one state inference followed by the EFE of
every policy and q(pi) on its posterior (ours: the likelihood and Policies built once;
pymdp: the same two calls jitted, warm, float64, each waited for). Without the peers extra
the rows hold ours alone (``pymdp_us`` None) and ``discrete_sizes_note`` says why.
"""

from __future__ import annotations

import importlib.util
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from shared.aif import discrete as dm


@dataclass
class Model:
    """A random discrete model: A, B, C (normalised), D, the policies and one outcome."""

    A: list[np.ndarray]
    A_factor_list: list[list[int]]
    B: list[np.ndarray]
    C: list[np.ndarray]
    D: list[np.ndarray]
    policies: np.ndarray
    obs: list[int]


def _columns(rng: np.random.Generator, shape: Sequence[int], concentration: float) -> np.ndarray:
    """Random conditional distributions along axis 0 (Dirichlet columns)."""
    x = rng.gamma(concentration, size=tuple(shape))
    return x / x.sum(axis=0, keepdims=True)


def random_model(
    rng: np.random.Generator,
    num_states: Sequence[int],
    num_obs: Sequence[int],
    A_factor_list: Sequence[Sequence[int]],
    num_controls: Sequence[int],
    horizon: int = 1,
    concentration: float = 1.0,
) -> Model:
    """A seeded random model (A columns Dirichlet(concentration), C ~ N(0, 1) normalised)."""
    deps = [list(d) for d in A_factor_list]
    A = [
        _columns(rng, [n_o, *[num_states[f] for f in d]], concentration)
        for n_o, d in zip(num_obs, deps, strict=True)
    ]
    B = [_columns(rng, [n, n, u], 1.0) for n, u in zip(num_states, num_controls, strict=True)]
    C = dm.normalise_C([rng.normal(size=n) for n in num_obs])
    D = [_columns(rng, [n], 1.0) for n in num_states]
    policies = dm.construct_policies(num_controls, horizon)
    obs = [int(rng.integers(n)) for n in num_obs]
    return Model(A, deps, B, C, D, policies, obs)


def bench_models(rng: np.random.Generator) -> dict[str, Model]:
    """The two benchmark models."""
    return {
        "2f": random_model(rng, [10, 10], [8, 8, 6], [[0], [0, 1], [1]], [10, 5]),
        "3f": random_model(
            rng, [20, 20, 20], [6, 8, 8, 10], [[0, 1, 2], [0, 1], [1, 2], [2]], [5, 5, 5]
        ),
    }


#: The size sweep below the benchmark's two models: (num_states, num_obs, A_factor_list,
#: num_controls, horizon), from one factor of 3 states and 4 policies up.
SMALL_SIZES: tuple[tuple[list[int], list[int], list[list[int]], list[int], int], ...] = (
    ([3], [3], [[0]], [4], 1),
    ([4], [4, 3], [[0], [0]], [2], 2),
    ([6], [5, 4], [[0], [0]], [3], 2),
    ([6], [5, 4], [[0], [0]], [3], 4),
    ([3, 3], [3, 3], [[0, 1], [1]], [3, 3], 1),
    ([4, 4], [4, 3], [[0, 1], [0]], [2, 2], 2),
    ([5, 4], [4, 3], [[0, 1], [0]], [2, 2], 3),
    ([6, 5], [5, 4, 3], [[0, 1], [1], [0]], [3, 3], 2),
    ([4, 4, 4], [4, 4, 3], [[0, 1, 2], [1, 2], [0]], [2, 2, 2], 1),
)


def size_models() -> list[Model]:
    """The sweep's models: one seeded random model per row of :data:`SMALL_SIZES`, then the
    benchmark's "2f" and "3f" (the same models as the per-model figures)."""
    rng = np.random.default_rng(1)
    small = [random_model(rng, ns, no, deps, nu, h) for ns, no, deps, nu, h in SMALL_SIZES]
    return small + list(bench_models(np.random.default_rng(0)).values())


def ours(model: Model) -> tuple[Callable[[], Any], Callable[[Any], Any]]:
    """Our inference and EFE (+ policy posterior) as two closures."""
    lik = dm.DenseLikelihood(model.A, model.A_factor_list)
    policies = dm.Policies(model.policies)  # the roll-out plan, built once like pymdp's jit

    def infer() -> list[np.ndarray]:
        return dm.infer_states(lik, model.obs, model.D, num_iter=16).qs

    def efe(qs: list[np.ndarray]) -> np.ndarray:
        G = dm.expected_free_energy(lik, model.B, model.C, qs, policies)
        return dm.policy_posterior(G)

    return infer, efe


def pymdp_calls(model: Model) -> tuple[Callable[[], Any], Callable[[Any], Any]]:
    """pymdp's FPI and policy inference, float64, each under jax.jit with the model's
    structure (dependencies, iterations) closed over, as pymdp's own jitted calls and
    tests/test_aif_pymdp.py run them (equinox.filter_jit would add ~150 us of Python per
    call to pymdp's figures)."""
    import jax

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    from pymdp.algos import run_factorized_fpi
    from pymdp.control import update_posterior_policies

    A = [jnp.asarray(a) for a in model.A]
    B = [jnp.asarray(b) for b in model.B]
    C = [jnp.asarray(c) for c in model.C]
    D = [jnp.asarray(d) for d in model.D]
    E = jnp.ones(len(model.policies)) / len(model.policies)
    pol = jnp.asarray(model.policies)
    obs = [
        jax.nn.one_hot(o, a.shape[0], dtype=jnp.float64) for o, a in zip(model.obs, A, strict=True)
    ]
    deps = model.A_factor_list
    b_deps = [[f] for f in range(len(B))]

    @jax.jit
    def infer(A, obs, D):
        return run_factorized_fpi(A, obs, D, deps, num_iter=16)

    @jax.jit
    def efe(qs, A, B, C, E, pol):
        return update_posterior_policies(pol, qs, A, B, C, E, None, None, deps, b_deps, gamma=1.0)

    def run_infer() -> Any:
        return jax.block_until_ready(infer(A, obs, D))

    def run_efe(qs: Any) -> Any:
        return jax.block_until_ready(efe(qs, A, B, C, E, pol))

    return run_infer, run_efe


def _interleaved_us(
    fns: dict[str, Callable[[], Any]], repeats: int, number: int
) -> dict[str, float]:
    """Best over ``repeats`` rounds of the mean time of ``number`` calls, microseconds.

    The calls take turns within each round, so a busy machine slows all of them alike;
    the best round (timeit's rule) is the least disturbed by the other processes.
    """
    for fn in fns.values():
        fn()  # warm (and, for jitted calls, compile)
    times: dict[str, list[float]] = {k: [] for k in fns}
    for _ in range(repeats):
        for key, fn in fns.items():
            # A pause between blocks lets the previous call's threads (XLA's pool) go idle,
            # so no block pays for the one before it.
            time.sleep(0.005)
            t0 = time.perf_counter()
            for _ in range(number):
                fn()
            times[key].append((time.perf_counter() - t0) / number)
    return {k: float(np.min(v) * 1e6) for k, v in times.items()}


# What `bench` says in place of pymdp's figures when the peers extra is not installed.
PEERS_MISSING = "not installed: pip install -e '.[peers]' to time pymdp beside ours"


def peers_installed() -> bool:
    """Whether pymdp and its JAX stack (the ``peers`` extra) can be imported."""
    return all(importlib.util.find_spec(name) is not None for name in ("pymdp", "jax", "equinox"))


def bench_sizes(
    repeats: int,
    number: int,
    peers: bool | None = None,
    models: Sequence[Model] | None = None,
) -> list[dict[str, Any]]:
    """Per model (:func:`size_models` by default): microseconds of one state inference plus
    the EFE and q(pi) of every policy, ours and pymdp's (None without the peers extra), best
    of ``repeats`` interleaved rounds of ``number`` calls."""
    peers = peers_installed() if peers is None else peers
    rows = []
    for model in size_models() if models is None else models:
        fns: dict[str, Callable[[], Any]] = {}
        calls = [("ours", ours(model))] + ([("pymdp", pymdp_calls(model))] if peers else [])
        for label, (infer, efe) in calls:
            fns[label] = lambda i=infer, e=efe: e(i())
        times = _interleaved_us(fns, repeats, number)
        rows.append(
            {
                "states": [int(d.size) for d in model.D],
                "factors": len(model.D),
                "policies": len(model.policies),
                "horizon": int(model.policies.shape[1]),
                "ours_us": round(times["ours"], 1),
                "pymdp_us": round(times["pymdp"], 1) if peers else None,
            }
        )
    return rows


def bench_discrete(quick: bool) -> dict[str, Any]:
    """Per-model and headline timings of ours and pymdp's inference and EFE; without the
    peers extra, ours alone and ``pymdp`` saying how to install it."""
    repeats, number = (15, 30) if quick else (31, 100)
    peers = peers_installed()
    out: dict[str, Any] = {}
    for name, model in bench_models(np.random.default_rng(0)).items():
        fns: dict[str, Callable[[], Any]] = {}
        calls = [("discrete", ours(model))] + ([("pymdp", pymdp_calls(model))] if peers else [])
        for label, (infer, efe) in calls:
            qs = infer()
            fns[f"{label}_infer_us_{name}"] = infer
            fns[f"{label}_efe_us_{name}"] = lambda e=efe, q=qs: e(q)
        out.update(_interleaved_us(fns, repeats, number))
        if peers:
            mine = out[f"discrete_infer_us_{name}"] + out[f"discrete_efe_us_{name}"]
            theirs = out[f"pymdp_infer_us_{name}"] + out[f"pymdp_efe_us_{name}"]
            out[f"discrete_speedup_{name}"] = theirs / mine
    headline = ("discrete_infer_us", "discrete_efe_us") + (
        ("pymdp_infer_us", "pymdp_efe_us") if peers else ()
    )
    for key in headline:
        out[key] = out[f"{key}_3f"]
    out["discrete_sizes"] = bench_sizes(*((7, 20) if quick else (21, 100)), peers=peers)
    if not peers:
        out["pymdp"] = PEERS_MISSING
        out["discrete_sizes_note"] = "pymdp_us: " + PEERS_MISSING
    return out


def sizes_table(result: dict[str, Any]) -> Any:
    """``discrete_sizes`` of a bench result as a rich Table (one row per model), for the
    printed report."""
    from rich.table import Table

    table = Table(title="discrete engine by size: infer_states + EFE, us per call")
    columns = ("states", "factors", "policies", "horizon", "ours us", "pymdp us", "pymdp / ours")
    for column in columns:
        table.add_column(column, justify="right")
    for row in result.get("discrete_sizes", []):
        ours_us, pymdp_us = row["ours_us"], row["pymdp_us"]
        table.add_row(
            " x ".join(str(n) for n in row["states"]),
            str(row["factors"]),
            str(row["policies"]),
            str(row["horizon"]),
            f"{ours_us:,.1f}",
            "-" if pymdp_us is None else f"{pymdp_us:,.1f}",
            "-" if pymdp_us is None else f"{pymdp_us / ours_us:.2f}",
        )
    if "discrete_sizes_note" in result:
        table.caption = result["discrete_sizes_note"]
    return table


if __name__ == "__main__":
    import json

    print(json.dumps(bench_discrete(quick=True), indent=1))
