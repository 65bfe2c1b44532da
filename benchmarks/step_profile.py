"""What one off-policy env step costs: kernel_rl's SAC and TD3 against SB3's SAC and the step's
own matrix products.

    python -m benchmarks.step_profile [--tasks Pendulum-v1,InvertedDoublePendulum-v5]
        [--steps 3000] [--rounds 2] [--threads 1[,2]] [--out reports/step_profile]

Per task, in one process, ``--rounds`` rounds alternating every learner at every thread count
of ``--threads`` (so that a drift of the host's speed falls on each alike; the first count,
one torch thread by default, is the main table's, the others a table of their own):

- ``kernel_rl_sac``: ``python train.py env=<group> algorithm=sac env.batch_size=1`` (the suite's
  row: its group's actor, one env copy, a gradient step per env step);
- ``kernel_rl_td3``: the same with ``algorithm=td3`` (its own default critics, [400, 300]), and
  ``kernel_rl_td3@256`` with SAC's [256, 256] critics (TD3's arithmetic per step is then below
  SAC's: no entropy term, one critic and every second step for the actor);
- ``kernel_rl_sac@compile``: the SAC row with ``algorithm.compile=true`` (the critic ensembles
  through ``torch.compile``; its compilation falls in the skipped first steps);
- ``sb3_sac``: Stable-Baselines3's SAC with SB3's defaults (one gradient step per env step, a
  batch of 256, [256, 256] networks) and rl-zoo3's learning rate where the task has an entry.

Each run trains ``--steps`` env steps; its wall per env step is the slope of the wall clock
against env steps after the first ``SKIP`` (start-up, the first landmark draw), evaluation
excluded. One more kernel_rl SAC run under ``torch.profiler`` splits its step into the
learner's profiler ranges over one iteration (``step/*``: collection, replay sampling, the
losses' forward with the capture, the backward, Adam, the actor's step, the targets, the replay's extension and the landmark refresh;
their self times, scaled to the unprofiled wall). Beside them, the **roofline**: the step's
matrix products (the critics' forward and backward, the kernel rows of f) timed as bare
float32 GEMMs of the same shapes in the same process, the least a step can cost at this host's
GEMM rate. Prints and writes ``<out>/step_profile.json`` and ``<out>/step_profile.md``: wall per
env step, its ratio to SB3's SAC and to the roofline, TD3's to SAC's, and the phase split.
"""

from __future__ import annotations

import argparse
import json
import math
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from benchmarks.suite import provenance, tasks, zoo_hyperparams

ROOT = Path(__file__).resolve().parents[1]
#: env steps left out of each slope (start-up, the buffer filling, the first landmark draw)
SKIP = 600
PHASES = ("collect", "extend", "refresh", "sample", "losses", "backward", "adam", "actor",
          "targets")  # fmt: skip
LEARNERS = ("kernel_rl_sac", "sb3_sac", "kernel_rl_td3", "kernel_rl_td3@256",
            "kernel_rl_sac@compile")  # fmt: skip
#: the overrides of a kernel_rl variant ``<algorithm>@<variant>`` beside ``algorithm=<algorithm>``
VARIANTS = {"256": ["algorithm.hidden=[256,256]"], "compile": ["algorithm.compile=true"]}


def slope(marks: list[tuple[int, float]]) -> float:
    """Seconds per env step between the first mark at or after ``SKIP`` and the last."""
    after = [(s, t) for s, t in marks if s >= SKIP]
    (s0, t0), (s1, t1) = after[0], after[-1]
    return (t1 - t0) / (s1 - s0)


def kernel_overrides(
    task: str, algorithm: str, steps: int, run_dir: Path, threads: int = 1
) -> list[str]:
    from kernel_rl.run.cli import compose_config

    group = tasks()[task].env_group
    max_steps = int(compose_config([f"env={group}"]).env.max_steps)
    iterations = math.ceil(steps / max_steps)
    base, _, variant = algorithm.partition("@")
    return [f"env={group}", f"algorithm={base}", "env.batch_size=1",
            f"algorithm.iterations={iterations}", f"eval.every={iterations + 1}",
            "eval.episodes=1", f"checkpoint_every={iterations + 1}", "plots=false",
            "logger.progress=false", f"threads={threads}", f"run_dir={run_dir}",
            *VARIANTS.get(variant, [])]  # fmt: skip


def time_kernel_rl(
    task: str, algorithm: str, steps: int, threads: int = 1, hook: Callable[[], None] = lambda: None
) -> float:
    """Seconds per env step of a kernel_rl run on ``threads`` torch threads (see the module
    docstring); ``hook()`` after each iteration."""
    from kernel_rl.run.cli import compose_config
    from kernel_rl.run.loop import run

    marks: list[tuple[int, float]] = []
    with tempfile.TemporaryDirectory() as tmp:
        cfg = compose_config(kernel_overrides(task, algorithm, steps, Path(tmp) / "run", threads))
        run(cfg, on_iteration=lambda actor, state: (
            marks.append((state.env_steps, time.perf_counter())), hook()))  # fmt: skip
    return slope(marks)


def time_sb3_sac(task: str, steps: int, threads: int = 1) -> float:
    """Seconds per env step of SB3's SAC on ``threads`` torch threads (SB3's defaults, rl-zoo3's
    learning rate where the task has an entry)."""
    import gymnasium as gym
    import stable_baselines3 as sb3
    from stable_baselines3.common.callbacks import BaseCallback

    t = tasks()[task]
    try:
        lr = {"learning_rate": zoo_hyperparams("sac", t.gym_id)["learning_rate"]}
    except (ValueError, KeyError):
        lr = {}
    marks: list[tuple[int, float]] = []

    class Mark(BaseCallback):
        def _on_step(self) -> bool:
            if self.num_timesteps % 200 == 0:
                marks.append((self.num_timesteps, time.perf_counter()))
            return True

    torch.set_num_threads(threads)
    model = sb3.SAC("MlpPolicy", gym.make(t.gym_id), seed=0, device="cpu", verbose=0, **lr)
    model.learn(total_timesteps=steps, callback=Mark())
    return slope(marks)


def phase_split(task: str, steps: int) -> dict[str, float]:
    """The kernel_rl SAC step's profiler ranges over its third iteration (a profile of the whole
    run grows by gigabytes): each phase's share of their sum."""
    from torch.profiler import ProfilerActivity, profile, schedule

    window = schedule(wait=1, warmup=1, active=1, repeat=1)
    with profile(activities=[ProfilerActivity.CPU], schedule=window) as prof:
        time_kernel_rl(task, "sac", steps, hook=prof.step)
    torch.set_num_threads(1)
    totals = {p: 0.0 for p in PHASES}
    for event in prof.key_averages():
        name = event.key.removeprefix("step/")
        if event.key.startswith("step/") and name in totals:
            totals[name] += event.cpu_time_total
    total = sum(totals.values())
    return {p: v / total for p, v in totals.items()} if total else {}


def gemm_seconds(m: int, k: int, n: int, repeats: int = 20) -> float:
    """The best of ``repeats`` float32 [m, k] @ [k, n] products."""
    a, b = torch.randn(m, k), torch.randn(k, n)
    for _ in range(3):
        a @ b
    best = math.inf
    for _ in range(repeats):
        start = time.perf_counter()
        a @ b
        best = min(best, time.perf_counter() - start)
    return best


def step_gemms(d: int, a: int, hidden: list[int], batch: int, basis: int, td3: bool
               ) -> list[tuple[int, int, int, float]]:  # fmt: skip
    """(m, k, n, count per env step) of one gradient step's matrix products: each twin
    critic's forward at (s, a), its target at s' and the actor's objective at the actor's
    action; the critics' backward (input and weight gradients); the actor objective's input
    gradients; f's kernel rows at s and s' and the actor step's Phi^T g (SAC; TD3's actor every
    second step, one critic)."""
    widths = [d + a, *hidden, 1]
    layers = list(zip(widths[:-1], widths[1:], strict=True))
    out: list[tuple[int, int, int, float]] = []
    actor_nets, actor_rate = (1, 0.5) if td3 else (2, 1.0)
    for i, (fan_in, fan_out) in enumerate(layers):
        out.append((batch, fan_in, fan_out, 2 * 2 + actor_nets * actor_rate))  # forwards
        out.append((fan_in, batch, fan_out, 2))  # the critic's weight gradients
        if i > 0:
            out.append((batch, fan_out, fan_in, 2))  # the critic's input gradients
        out.append((batch, fan_out, fan_in, actor_nets * actor_rate))  # the actor's
    kernel_rate = 1 + actor_rate  # f at s' (SAC: the current actor; TD3: the target) and at s
    out.append((batch, d, basis, kernel_rate + actor_rate))  # distances, and the actor step's
    out.append((batch, basis, a, kernel_rate))  # f's values
    out.append((basis, batch, a, actor_rate))  # Phi^T g
    return out


def roofline(task: str, algorithm: str) -> float:
    """Seconds of the step's matrix products per env step, as bare GEMMs."""
    from kernel_rl.run.cli import compose_config
    from kernel_rl.run.validation import validate

    with tempfile.TemporaryDirectory() as tmp:
        cfg = validate(compose_config(kernel_overrides(task, algorithm, 1000, Path(tmp))))
    import gymnasium as gym

    env = gym.make(tasks()[task].gym_id)
    d, a = int(np.prod(env.observation_space.shape)), int(np.prod(env.action_space.shape))
    alg = cfg.algorithm
    shapes = step_gemms(d, a, list(alg.hidden), int(alg.batch_size), int(alg.basis_size),
                        td3=algorithm.startswith("td3"))  # fmt: skip
    return sum(count * gemm_seconds(m, k, n) for m, k, n, count in shapes)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", default="Pendulum-v1,InvertedDoublePendulum-v5")
    parser.add_argument("--steps", type=int, default=3000)
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--learners", default=",".join(LEARNERS))
    parser.add_argument("--no-phases", action="store_true", help="skip the profiled run")
    parser.add_argument("--threads", default="1",
                        help="comma-separated torch thread counts (the first: the main table)")  # fmt: skip
    parser.add_argument("--out", default=str(ROOT / "reports" / "step_profile"))
    args = parser.parse_args(argv)
    threads = [int(n) for n in args.threads.split(",")]

    def runner(name: str, task: str, n: int) -> float:
        if name == "sb3_sac":
            return time_sb3_sac(task, args.steps, n)
        return time_kernel_rl(task, name.removeprefix("kernel_rl_"), args.steps, n)

    learners = args.learners.split(",")
    unknown = set(learners) - set(LEARNERS)
    if unknown:
        parser.error(f"unknown learners {sorted(unknown)}; known: {', '.join(LEARNERS)}")
    torch.set_num_threads(1)
    results: dict[str, dict] = {}
    for task in args.tasks.split(","):
        walls: dict[tuple[str, int], list[float]] = {(l, n): [] for n in threads for l in learners}
        for r in range(args.rounds):
            for (name, n), times in walls.items():
                times.append(runner(name, task, n))
                print(f"{task} round {r}: {name}, {n} thread(s), {times[-1] * 1e3:.2f} ms per "
                      "env step", flush=True)  # fmt: skip
        torch.set_num_threads(1)
        wall = {name: float(np.median(walls[name, threads[0]])) for name in learners}
        by_threads = {f"{name}@{n}": float(np.median(w)) * 1e3 for (name, n), w in walls.items()}
        roof = {"sac": roofline(task, "sac"), "td3": roofline(task, "td3"),
                "td3@256": roofline(task, "td3@256")}  # fmt: skip
        nan = {name: math.nan for name in LEARNERS}
        w = {**nan, **wall}
        results[task] = {
            "ms_per_env_step": {k: v * 1e3 for k, v in w.items()},
            "rounds": {f"{k}@{n}": [x * 1e3 for x in v] for (k, n), v in walls.items()},
            "ms_by_threads": by_threads,
            "roofline_ms": {k: v * 1e3 for k, v in roof.items()},
            "sac_over_sb3": w["kernel_rl_sac"] / w["sb3_sac"],
            "sac_over_roofline": w["kernel_rl_sac"] / roof["sac"],
            "td3_over_sac": w["kernel_rl_td3"] / w["kernel_rl_sac"],
            "td3_256_over_sac": w["kernel_rl_td3@256"] / w["kernel_rl_sac"],
            "compile_over_sac": w["kernel_rl_sac@compile"] / w["kernel_rl_sac"],
            "phases": {} if args.no_phases else phase_split(task, args.steps),
        }
        print(json.dumps({task: results[task]}, indent=1), flush=True)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    meta = {**provenance(), "steps": args.steps, "rounds": args.rounds, "skip": SKIP,
            "threads": threads, "date": time.strftime("%Y-%m-%d")}  # fmt: skip
    (out / "step_profile.json").write_text(json.dumps({"meta": meta, "tasks": results}, indent=1))
    (out / "step_profile.md").write_text(report(results, meta))
    print(f"wrote {out / 'step_profile.md'}")


def report(results: dict[str, dict], meta: dict) -> str:
    lines = [
        "# One off-policy env step: kernel_rl against SB3's SAC and the step's GEMMs", "",
        f"`{meta['command']}` ({meta['date']}, code {meta['commit']}, "
        f"{meta['threads'][0]} torch thread(s); medians of the rounds, each run's slope after its "
        f"first {meta['skip']} env steps).", "",
        "| task | kernel_rl SAC ms | SB3 SAC ms | ratio | roofline ms | over roofline | "
        "TD3 ms (ratio to SAC) | TD3 at [256, 256] ms (ratio) | SAC, compiled critics ms (ratio) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]  # fmt: skip
    for task, r in results.items():
        ms = r["ms_per_env_step"]
        lines.append(
            f"| {task} | {ms['kernel_rl_sac']:.2f} | {ms['sb3_sac']:.2f} | "
            f"{r['sac_over_sb3']:.2f} | {r['roofline_ms']['sac']:.2f} | "
            f"{r['sac_over_roofline']:.2f} | {ms['kernel_rl_td3']:.2f} ({r['td3_over_sac']:.2f}) | "
            f"{ms['kernel_rl_td3@256']:.2f} ({r['td3_256_over_sac']:.2f}) | "
            f"{ms['kernel_rl_sac@compile']:.2f} ({r['compile_over_sac']:.2f}) |"
        )
    if len(meta["threads"]) > 1:  # every learner at every thread count, in the same rounds
        lines += ["", "By torch threads (ms per env step; ratio to the first count):", "",
                  "| task | learner | " + " | ".join(f"{n} thread(s)" for n in meta["threads"])
                  + " |", "|---|---" + "|---" * len(meta["threads"]) + "|"]  # fmt: skip
        for task, r in results.items():
            ms = r["ms_by_threads"]
            for name in sorted({k.rsplit("@", 1)[0] for k in ms}):
                first = ms[f"{name}@{meta['threads'][0]}"]
                cells = [f"{ms[f'{name}@{n}']:.2f} ({ms[f'{name}@{n}'] / first:.2f})"
                         for n in meta["threads"]]  # fmt: skip
                lines.append(f"| {task} | {name} | " + " | ".join(cells) + " |")
    profiled = {task: r["phases"] for task, r in results.items() if r["phases"]}
    if profiled:
        lines += ["", "Phase split of kernel_rl's SAC step (profiler ranges' share):", "",
                  "| task | " + " | ".join(PHASES) + " |",
                  "|---" * (len(PHASES) + 1) + "|"]  # fmt: skip
    for task, phases in profiled.items():
        lines.append(f"| {task} | " + " | ".join(f"{phases[p]:.0%}" for p in PHASES) + " |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
