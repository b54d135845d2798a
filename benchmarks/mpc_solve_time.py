"""MPC speed and optimality: predict time over a whole circle scenario, the batched MPC-in-the-loop throughput, and
the closed-loop cost of each setting against the converged NMPC.

Run: ``.venv/bin/python benchmarks/mpc_solve_time.py [--settings default sqp-rti paper ...] [--repeat 3]
[--batch 1 8 64] [--optimality]``.

- Per setting: ``predict`` wall time median/p99 (the whole call from Python: input checks, the solve, its
  statistics), the solver's own median, the median CPU time of the calling thread in ``predict`` (what a loaded
  machine inflates least; the threads of a mapped batch are not in it), the fallback count, the real-time factor
  ``episode duration / wall time`` with the policy and the env in the loop, and the ratio of the median predict
  time to the one-iteration ``sqpmethod`` (``sqp-rti``: ``sqpmethod`` capped at one iteration) measured in the same
  run.
- Batch (``--batch``): env-steps/s of a native vector env of N robots with the policy in the loop, the policy's
  batched ``predict`` looping over the envs (``loop``), one call mapped over 2 threads (``map``), or 2 worker
  processes holding half the robots each (``procs``: the loop in each, stepped in lock step from this process
  through pipes, as SB3's ``SubprocVecEnv`` would, the observations sent back every step).
- Breakdown (``--breakdown``): where one ``predict`` of the default (and of ``paper``) goes, in microseconds (medians
  over a whole circle replayed without the env): the Python around the solve, the compiled preparation, the QP
  (its interface and HPIPM), the compiled evaluation, and the rest of the step's MX graph.
- QP interface (``--qp-interface``): the default's QP (HPIPM called directly, its workspace kept between calls) against
  the same QP through CasADi's ``conic`` plugin (settings ``conic``, ``paper-conic``), both policies timed on each
  observation in turn, ratios.
- Optimality (``--optimality``): per paper scenario (circle, parking, regulation), the closed-loop cost
  (minus the episode return) of each setting against IPOPT solved to 1e-8 every step, and its median predict time.

Targets: 30 stages median predict <= 0.25 ms and p99 <= 0.6 ms; 300 stages median <= 3 ms; cost within 0.5 % of
the converged IPOPT setting; >= 3,000 env-steps/s at 64 envs. Timings on a shared machine vary: quote medians of
repeated runs, and ratios within one run. ``--markdown docs/tables`` writes the breakdown and optimality tables
that the Baseline page includes.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import casadi as ca
import gymnasium as gym
import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import wmr_gym  # noqa: E402,F401
from baselines.mpc import ADRCMPCPolicy, MPCConfig  # noqa: E402
from baselines.mpc_rti import BoundCall  # noqa: E402

PAPER_GRID = {"preview_steps": 300, "preview_dt": 0.01}

SETTINGS: dict[str, tuple[MPCConfig, dict]] = {
    # name: (config, env kwargs)
    "default": (MPCConfig(), {}),  # the real-time iteration: one Gauss-Newton QP step, HPIPM
    "rti-2": (MPCConfig(max_iter=2), {}),
    "rti-3": (MPCConfig(max_iter=3), {}),
    # HPIPM stopped at 1e-5 (stationarity, complementarity) instead of 1e-8: one QP iteration fewer.
    "fast": (MPCConfig(hpipm_tol=1e-5), {}),
    # The same QP through CasADi's conic HPIPM plugin (which sets HPIPM's workspace up on every call) instead of
    # the direct call with a persistent workspace (baselines/hpipm_qp.py): the same plans, bit for bit.
    "conic": (MPCConfig(qp_interface="conic"), {}),
    "converged": (MPCConfig.converged(), {}),  # the RTI's machinery to convergence
    "vm": (MPCConfig(codegen="vm"), {}),  # the RTI without compiled code
    "qrqp": (MPCConfig(qpsol="qrqp"), {}),
    "sqp-rti": (MPCConfig(solver="sqp-rti"), {}),  # sqpmethod capped at one iteration, exact Hessian, HPIPM
    "ipopt": (MPCConfig(solver="ipopt"), {}),
    "ipopt-1e-8": (MPCConfig(solver="ipopt", tol=1e-8), {}),  # the converged reference of --optimality
    # The paper's grid, 300 x 0.01 s, from an env whose preview has the same grid (no interpolation).
    "paper": (MPCConfig.paper(), PAPER_GRID),
    "paper-fast": (MPCConfig.paper(hpipm_tol=1e-5), PAPER_GRID),
    "paper-conic": (MPCConfig.paper(qp_interface="conic"), PAPER_GRID),
    "paper-sqp-rti": (MPCConfig.paper(solver="sqp-rti"), PAPER_GRID),
    "paper-ipopt": (MPCConfig.paper(solver="ipopt"), PAPER_GRID),
}

#: The setting each one's speed is compared with in the same run (sqp-rti, sqpmethod capped at one iteration, on the
#: same grid).
BASELINE = {name: ("paper-sqp-rti" if name.startswith("paper") else "sqp-rti") for name in SETTINGS}

#: Per grid, the default (the direct HPIPM QP) and its twin through CasADi's conic plugin (--qp-interface).
QP_TWINS = {"default": "conic", "paper": "paper-conic"}


def run(name: str, scenario: str = "circle") -> dict:
    """One whole episode of ``scenario`` with the setting ``name`` in the loop."""
    config, env_kwargs = SETTINGS[name]
    env = gym.make("WMRTrack-v0", scenario=scenario, disturbance="paper", **env_kwargs)
    t0 = time.perf_counter()
    policy = ADRCMPCPolicy.from_env(env, config)
    build = time.perf_counter() - t0
    obs, _ = env.reset(seed=0)
    solves, predicts, cpus, constraint, cost = [], [], [], 0.0, 0.0
    done = False
    t0 = time.perf_counter()
    while not done:
        start, cpu_start = time.perf_counter(), time.thread_time()
        action, _ = policy.predict(obs)
        predicts.append(time.perf_counter() - start)
        cpus.append(time.thread_time() - cpu_start)
        solves.append(policy.last_stats[0].wall_time)
        obs, reward, terminated, truncated, info = env.step(action)
        cost -= reward
        constraint = max(constraint, info["constraint_value"])
        done = terminated or truncated
    episode_wall = time.perf_counter() - t0
    ms, solve_ms = np.asarray(predicts[1:]) * 1e3, np.asarray(solves[1:]) * 1e3  # without the cold first solve
    env.close()
    return {
        "setting": name,
        "stages": config.horizon_steps,
        "solver": config.resolved_solver,
        "build_s": build,
        "median_ms": float(np.median(ms)),
        "p99_ms": float(np.percentile(ms, 99)),
        "max_ms": float(ms.max()),
        "solve_median_ms": float(np.median(solve_ms)),
        "first_ms": predicts[0] * 1e3,
        # CPU time of this thread in predict: what other processes on a loaded machine inflate least.
        "cpu_median_ms": float(np.median(cpus[1:]) * 1e3),
        "cpu_p99_ms": float(np.percentile(cpus[1:], 99) * 1e3),
        "fallbacks": policy.fallbacks,
        "solves": policy.solves,
        "max_constraint": constraint,
        "cost": cost,
        "rtf": len(predicts) * env.unwrapped.control_dt / episode_wall,
        "compiled": policy.compiled,
    }


def _batch_env_and_policy(n_envs: int, batch: str) -> tuple:
    """The batch table's native vector env of ``n_envs`` random references and its ADRC+MPC (default setting)."""
    vec = gym.make_vec(
        "WMRTrack-v0", num_envs=n_envs, vectorization_mode="vector_entry_point", scenario="random", disturbance="random"
    )
    return vec, ADRCMPCPolicy.from_env(vec, batch=batch)


def run_batch(n_envs: int, batch: str, steps: int = 100) -> dict:
    """MPC in the loop of a native vector env of ``n_envs`` random references: env-steps/s of ``predict`` plus the
    vector env's step (``batch="loop"``: one solver call per env from Python; ``"map"``: one mapped call)."""
    vec, policy = _batch_env_and_policy(n_envs, batch)
    obs, _ = vec.reset(seed=0)
    for _ in range(2):  # the cold solves (and building the mapped Functions) are not timed
        obs = vec.step(policy.predict(obs)[0])[0]
    t0, c0 = time.perf_counter(), time.process_time()
    for _ in range(steps):
        actions, _ = policy.predict(obs)
        obs = vec.step(actions)[0]
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    vec.close()
    # CPU time (all threads of this process) is what a loaded machine inflates least: env-steps per CPU-second times
    # the cores is what the same work gives where the cores are free.
    return {
        "n_envs": n_envs,
        "batch": batch,
        "steps_per_s": n_envs * steps / wall,
        "steps_per_cpu_s": n_envs * steps / cpu,
        "fallbacks": policy.fallbacks,
    }


def _batch_worker(conn, n_envs: int, seed: int) -> None:
    """One process of :func:`run_batch_processes`: a native vector env of ``n_envs`` robots and its ADRC+MPC
    (``batch="loop"``), stepped once per message; it sends the observations back."""
    vec, policy = _batch_env_and_policy(n_envs, "loop")
    obs, _ = vec.reset(seed=seed)
    while conn.recv():
        obs = vec.step(policy.predict(obs)[0])[0]
        conn.send(obs)
    conn.send(policy.fallbacks)
    vec.close()


def run_batch_processes(n_envs: int, steps: int = 100, processes: int = 2) -> dict:
    """:func:`run_batch`'s figure with the robots split over ``processes`` worker processes, each looping over its
    share; the step is timed from this process (send, step in every worker, receive the observations)."""
    import multiprocessing as mp

    if n_envs < processes:
        return {"n_envs": n_envs, "batch": "procs", "steps_per_s": float("nan"), "fallbacks": 0}
    ctx = mp.get_context("spawn")  # no fork of a process holding CasADi's threads
    pipes, workers = [], []
    for share in np.array_split(np.arange(n_envs), processes):  # the same references as run_batch's (seed + i)
        parent, child = ctx.Pipe()
        worker = ctx.Process(target=_batch_worker, args=(child, len(share), int(share[0])), daemon=True)
        worker.start()
        pipes.append(parent)
        workers.append(worker)

    def step() -> None:
        for conn in pipes:
            conn.send(True)
        for conn in pipes:
            conn.recv()

    for _ in range(2):  # the cold solves are not timed
        step()
    t0 = time.perf_counter()
    for _ in range(steps):
        step()
    wall = time.perf_counter() - t0
    fallbacks = 0
    for conn, worker in zip(pipes, workers):
        conn.send(False)
        fallbacks += conn.recv()
        worker.join()
    return {"n_envs": n_envs, "batch": "procs", "steps_per_s": n_envs * steps / wall, "fallbacks": fallbacks}


def breakdown(name: str, repeat: int) -> dict:
    """Median microseconds of each part of one warm ``predict`` of setting ``name`` (an ``"rti"`` one) over a whole
    circle: the episode is recorded once, then each part is timed on the recorded inputs, ``repeat`` passes."""
    config, env_kwargs = SETTINGS[name]
    env = gym.make("WMRTrack-v0", scenario="circle", disturbance="paper", **env_kwargs)
    policy = ADRCMPCPolicy.from_env(env, config)
    solver = policy.backend
    rti = solver.rti
    obs, _ = env.reset(seed=0)
    observations, records, warm_steps, done = [], [], set(), False
    while not done:
        warm = solver.warm[0] if solver.warm else None
        w_prev = warm.w.copy() if warm is not None and not warm.cold else None
        observations.append(obs)
        p = policy._parameters_one(obs.astype(np.float64))
        action, _ = policy.predict(obs)
        if w_prev is not None:
            warm_steps.add(len(observations) - 1)
            records.append((w_prev, p, np.asarray(policy.last_stats[0]._plan)))
        obs, _, terminated, truncated, _ = env.step(action)
        done = terminated or truncated
    env.close()
    lay = solver.problem.layout
    row_ub, sigma_ub = solver.problem.ubg[lay.row], solver.problem.ubx[lay.sigma[-1:]]
    # The QP inside an MX Function, called as the step calls it (a FunctionBuffer on the conic itself returned
    # wrong solutions, 0.16 off, in CasADi 3.8.2).
    names = ("h", "g", "a", "lba", "uba", "lbx", "ubx")
    qp_in = [ca.MX.sym(n, rti.qp.sparsity_in(n)) for n in names]
    qp_out = rti.qp(**dict(zip(names, qp_in)))
    qp_fn = ca.Function("qp_only", qp_in, [qp_out["x"], qp_out["lam_a"], qp_out["lam_x"]])
    step, prepare, evaluate, qp = (BoundCall(f) for f in (rti.warm, rti.prepare, rti.evaluate, qp_fn))
    linearization = rti.linearization["warm"]
    lin = []  # per record: the linearization point and the QP's inputs (nonzeros)
    for w_prev, p, plan in records:
        w_lin, *data = linearization(w_prev, p)
        lin.append((np.asarray(w_lin).ravel(), [np.asarray(ca.DM(d).nonzeros()) for d in data]))
        if len(lin) == 1:  # the QP timed alone is the step's QP
            np.testing.assert_allclose(qp(*lin[0][1])[0], plan - lin[0][0], atol=1e-9)

    calls = {
        "step Function (one CasADi call)": lambda i: step(records[i][0], records[i][1]),
        "preparation (compiled)": lambda i: prepare(lin[i][0], records[i][1][3:]),
        "QP (interface and HPIPM)": lambda i: qp(*lin[i][1]),
        "evaluation (compiled)": lambda i: evaluate(
            records[i][2], records[i][1][:3], records[i][1][3:], row_ub, sigma_ub
        ),
    }
    times: dict[str, list[float]] = {"predict": [], **{part: [] for part in calls}}
    replay = ADRCMPCPolicy.from_env(gym.make("WMRTrack-v0", scenario="circle", **env_kwargs), config)
    for _ in range(repeat):
        # The recorded episode again (so the same warm starts), each warm predict followed by its parts on the same
        # inputs: interleaved, so a neighbour's load on the shared machine shifts all parts alike.
        replay.reset(1)
        i = 0
        for k, o in enumerate(observations):
            t0 = time.perf_counter()
            replay.predict(o)
            if k not in warm_steps:
                continue
            times["predict"].append(time.perf_counter() - t0)
            for part, call in calls.items():
                t0 = time.perf_counter()
                call(i)
                times[part].append(time.perf_counter() - t0)
            i += 1
    parts = {part: float(np.median(t) * 1e6) for part, t in times.items()}
    parts["Python around the step"] = parts["predict"] - parts["step Function (one CasADi call)"]
    parts["rest of the step (MX graph, QP residuals)"] = parts["step Function (one CasADi call)"] - sum(
        parts[k] for k in ("preparation (compiled)", "QP (interface and HPIPM)", "evaluation (compiled)")
    )
    return parts


def breakdown_table(names: list[str], repeat: int) -> str:
    """Print the per-part table of one warm ``predict``; return it as markdown (:func:`breakdown_markdown`)."""
    results = {name: breakdown(name, repeat) for name in names}
    print(
        f"\n{'part of one warm predict (us, medians; whole circle replayed without the env)':<58}"
        + "".join(f"{name:>14}" for name in names)
    )
    for part in results[names[0]]:
        print(f"{part:<58}" + "".join(f"{results[name][part]:>14.1f}" for name in names), flush=True)
    return breakdown_markdown(results)


def breakdown_markdown(results: dict[str, dict[str, float]]) -> str:
    """``setting -> part -> us`` as a markdown table, one column per setting: the time and its share of the whole
    ``predict`` (the share is what carries over to another machine)."""
    names = list(results)
    lines = [
        "| part of one warm `predict` | " + " | ".join(f"`{n}` [us] | share" for n in names) + " |",
        "|---|" + "---|---|" * len(names),
    ]
    for part in results[names[0]]:
        lines.append(
            f"| {part} | "
            + " | ".join(
                f"{results[n][part]:.1f} | {100 * results[n][part] / results[n]['predict']:.0f} %" for n in names
            )
            + " |"
        )
    return "\n".join(lines) + "\n"


def median_run(name: str, repeat: int, scenario: str = "circle") -> dict:
    """The run with the median ``median_ms`` of ``repeat`` runs, with the median RTF."""
    results = [run(name, scenario) for _ in range(repeat)]
    r = dict(results[int(np.argsort([x["median_ms"] for x in results])[len(results) // 2])])
    r["rtf"] = float(np.median([x["rtf"] for x in results]))
    return r


def speed_table(names: list[str], repeat: int) -> None:
    print(
        f"{'setting':<14} {'N':>4} {'solver':<8} {'predict':>8} {'p99':>7} {'max':>7} {'solve':>7} {'cpu':>7} "
        f"{'cpu p99':>7} {'first':>7} {'ratio':>6} {'fallback':>9} {'max c(u)':>9} {'RTF':>6}  "
        "(ms; whole 30 s circle, paper disturbance; cpu: this thread's CPU time in predict, median; "
        f"ratio: median predict / sqpmethod capped at one iteration's "
        f"({'/'.join(sorted(set(BASELINE[n] for n in names)))}) in this run)"
    )
    needed = list(dict.fromkeys([BASELINE[n] for n in names] + names))
    results = {name: median_run(name, repeat) for name in needed}
    for name in names:
        r, base = results[name], results[BASELINE[name]]
        print(
            f"{name:<14} {r['stages']:>4} {r['solver']:<8} {r['median_ms']:>8.3f} {r['p99_ms']:>7.3f} "
            f"{r['max_ms']:>7.2f} {r['solve_median_ms']:>7.3f} {r['cpu_median_ms']:>7.3f} "
            f"{r['cpu_p99_ms']:>7.3f} {r['first_ms']:>7.2f} "
            f"{r['median_ms'] / base['median_ms']:>6.2f} {r['fallbacks']:>4}/{r['solves']:<4} "
            f"{r['max_constraint']:>9.6f} {r['rtf']:>6.1f}",
            flush=True,
        )


def paired_run(name: str, twin: str) -> dict:
    """One circle episode with two settings of the same grid in the loop, each ``predict`` timed on the same
    observation one after the other (in alternating order), so both see the machine in the same state (a shared
    machine's load and its processor's speed change on scales of seconds); the env follows ``name``'s commands.

    :return: per setting its median and p99 predict time [ms] and closed-loop cost, and the largest difference of
        the two settings' commands.
    """
    (config, env_kwargs), (twin_config, _) = SETTINGS[name], SETTINGS[twin]
    env = gym.make("WMRTrack-v0", scenario="circle", disturbance="paper", **env_kwargs)
    policies = {name: ADRCMPCPolicy.from_env(env, config), twin: ADRCMPCPolicy.from_env(env, twin_config)}
    times: dict[str, list[float]] = {name: [], twin: []}
    costs = {name: 0.0, twin: 0.0}
    obs, _ = env.reset(seed=0)
    gap, done, k = 0.0, False, 0
    while not done:
        actions = {}
        for setting in (name, twin) if k % 2 == 0 else (twin, name):
            start = time.perf_counter()
            actions[setting], _ = policies[setting].predict(obs)
            times[setting].append(time.perf_counter() - start)
        gap = max(gap, float(np.abs(actions[name] - actions[twin]).max()))
        obs, reward, terminated, truncated, _ = env.step(actions[name])
        costs[name] -= reward
        done, k = terminated or truncated, k + 1
    env.close()
    result: dict = {"stages": config.horizon_steps, "command_gap": gap}
    for setting, t in times.items():
        ms = np.asarray(t[1:]) * 1e3  # without the cold first solve
        result[setting] = {"median_ms": float(np.median(ms)), "p99_ms": float(np.percentile(ms, 99))}
    result["cost"] = costs[name]
    return result


def qp_interface_table(names: list[str], repeat: int) -> None:
    """The direct QP against the conic one on the same grid (:func:`paired_run`, ``repeat`` episodes): medians of the
    per-episode figures and their ratios."""
    print(
        f"\n{'grid':<8} {'N':>4} {'predict':>8} {'conic':>7} {'ratio':>6} {'p99':>7} {'conic':>7} {'ratio':>6} "
        f"{'cost':>12} {'max |du|':>9}   (ms, medians over {repeat} episodes of the 30 s circle, both settings' "
        "predict on each observation in turn; ratio: direct / conic; du: the two settings' commands' difference)"
    )
    for name in names:
        twin = QP_TWINS[name]
        runs = [paired_run(name, twin) for _ in range(repeat)]
        cells = []
        for key in ("median_ms", "p99_ms"):
            direct = float(np.median([r[name][key] for r in runs]))
            conic = float(np.median([r[twin][key] for r in runs]))
            cells.append(f"{direct:>8.3f} {conic:>7.3f} {direct / conic:>6.2f}")
        print(
            f"{name:<8} {runs[0]['stages']:>4} "
            + " ".join(cells)
            + f" {runs[0]['cost']:>12.8g} {max(r['command_gap'] for r in runs):>9.1e}",
            flush=True,
        )


def optimality_table(names: list[str], repeat: int) -> str:
    """Print the cost gaps of each setting to IPOPT solved to 1e-8 and its median predict time; return the table as
    markdown (:func:`optimality_markdown`)."""
    scenarios = ("circle", "parallel_parking", "regulation")
    table: dict[str, tuple[list[float], float]] = {}
    print(
        f"\n{'setting':<12} "
        + " ".join(f"{s + ' cost gap':>24}" for s in scenarios)
        + f" {'median predict (circle)':>24}   (cost gap: closed-loop cost over ipopt-1e-8's, minus 1)"
    )
    reference = {s: run("ipopt-1e-8", s) for s in scenarios}
    for name in ["ipopt-1e-8", *names]:
        rows = {s: (reference[s] if name == "ipopt-1e-8" else run(name, s)) for s in scenarios}
        timing = median_run(name, repeat)["median_ms"]
        gaps = [rows[s]["cost"] / reference[s]["cost"] - 1.0 for s in scenarios]
        print(f"{name:<12} " + " ".join(f"{100 * g:>+23.3f}%" for g in gaps) + f" {timing:>21.3f} ms", flush=True)
        table[name] = (gaps, timing)
    print("reference costs: " + ", ".join(f"{s} {reference[s]['cost']:.6g}" for s in scenarios))
    return optimality_markdown(table, {s: reference[s]["cost"] for s in scenarios})


def optimality_markdown(table: dict[str, tuple[list[float], float]], reference: dict[str, float]) -> str:
    """``setting -> (cost gap per scenario, median predict [ms])`` as a markdown table, with each setting's time as
    a ratio to the default's (measured in the same run)."""
    scenarios = list(reference)
    base = table.get("default", next(iter(table.values())))[1]
    lines = [
        "| setting | " + " | ".join(f"{s} cost gap" for s in scenarios) + " | median `predict` [ms] | / default's |",
        "|---|" + "---|" * (len(scenarios) + 2),
    ]
    for name, (gaps, timing) in table.items():
        lines.append(
            f"| `{name}` | " + " | ".join(f"{100 * g:+.3f} %" for g in gaps) + f" | {timing:.3f} | "
            f"{timing / base:.2f} |"
        )
    lines += [
        "",
        "Cost gap: the closed-loop cost (minus the return, whole episode, paper disturbance) over that of "
        "IPOPT solved to 1e-8 every step, minus 1; its costs: "
        + ", ".join(f"{s} {c:.6g}" for s, c in reference.items())
        + ". Time: the whole 30 s circle.",
    ]
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument(
        "--settings",
        nargs="*",
        default=["default", "sqp-rti", "ipopt", "paper", "paper-sqp-rti"],
        choices=list(SETTINGS),
    )
    parser.add_argument("--repeat", type=int, default=3, help="episodes per setting (medians are printed)")
    parser.add_argument(
        "--batch",
        nargs="*",
        type=int,
        default=[1, 8, 64],
        help="batch sizes of the loop-versus-map throughput table (none: skip it)",
    )
    parser.add_argument("--batch-steps", type=int, default=100, help="timed steps per batch run")
    parser.add_argument(
        "--breakdown",
        nargs="*",
        choices=[n for n, (c, _) in SETTINGS.items() if c.solver == "rti"],
        help="also the per-part time of one predict of these settings (none given: default paper)",
    )
    parser.add_argument(
        "--qp-interface",
        nargs="*",
        choices=list(QP_TWINS),
        help="also the direct HPIPM QP against CasADi's conic one on these grids, timed on each "
        "observation in turn (none given: default paper)",
    )
    parser.add_argument(
        "--optimality", action="store_true", help="also the cost-gap table against IPOPT to 1e-8 (several minutes)"
    )
    parser.add_argument(
        "--optimality-settings",
        nargs="*",
        default=["default", "rti-2", "rti-3", "converged", "sqp-rti", "ipopt"],
        choices=list(SETTINGS),
    )
    parser.add_argument(
        "--markdown",
        metavar="DIR",
        help="also write the --breakdown and --optimality tables as DIR/mpc-breakdown.md and "
        "DIR/mpc-optimality.md (the Baseline page includes docs/tables/)",
    )
    args = parser.parse_args()
    tables: dict[str, str] = {}
    if args.settings:
        speed_table(args.settings, args.repeat)
    if args.batch:
        print(
            f"\n{'envs':>5} {'loop env-steps/s':>17} {'map env-steps/s':>16} {'map/loop':>9} {'map per CPU-s':>14}"
            f" {'procs env-steps/s':>18} {'procs/map':>10}"
            f"   (default setting, native vector env, random references and disturbances, {args.batch_steps} steps; "
            "map: 2 threads; per CPU-s: env-steps per second of this process's CPU time; procs: 2 processes)"
        )
    for n_envs in args.batch:
        loop, mapped, procs = [], [], []
        for _ in range(args.repeat):  # interleaved, so a change of the machine's state hits all three alike
            loop.append(run_batch(n_envs, "loop", args.batch_steps))
            mapped.append(run_batch(n_envs, "map", args.batch_steps))
            procs.append(run_batch_processes(n_envs, args.batch_steps))
        lo = float(np.median([x["steps_per_s"] for x in loop]))
        ma = float(np.median([x["steps_per_s"] for x in mapped]))
        pr = float(np.median([x["steps_per_s"] for x in procs]))
        per_cpu = float(np.median([x["steps_per_cpu_s"] for x in mapped]))
        print(
            f"{n_envs:>5} {lo:>17.0f} {ma:>16.0f} {ma / lo:>8.2f}x {per_cpu:>14.0f} {pr:>18.0f} {pr / ma:>9.2f}x"
            f"   fallbacks {loop[0]['fallbacks']}/{mapped[0]['fallbacks']}/{procs[0]['fallbacks']}",
            flush=True,
        )
    if args.breakdown is not None:
        tables["mpc-breakdown.md"] = breakdown_table(args.breakdown or ["default", "paper"], args.repeat)
    if args.qp_interface is not None:
        qp_interface_table(args.qp_interface or list(QP_TWINS), args.repeat)
    if args.optimality:
        tables["mpc-optimality.md"] = optimality_table(args.optimality_settings, args.repeat)
    if args.markdown:
        from speed_table import commit, machine  # this script's folder is on the path

        os.makedirs(args.markdown, exist_ok=True)
        # The header before any file is opened: opening one for writing would make the work tree look changed.
        header = (
            f"Written by `python benchmarks/mpc_solve_time.py {' '.join(sys.argv[1:])}` on {machine()}, "
            f"commit `{commit()}`, {time.strftime('%Y-%m-%d', time.gmtime())}.\n\n"
        )
        for name, text in tables.items():
            with open(os.path.join(args.markdown, name), "w") as f:
                f.write(header + text)


if __name__ == "__main__":
    main()
