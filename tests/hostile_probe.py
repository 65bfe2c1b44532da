"""A probe of hostile inputs: config overrides, env options, files, multirun, the Python API and
signals, each run and classified by what the code did with it.

Each ``Case`` either expects a refusal (an error matching ``expect``, which names the key or
input at fault) or an outcome that its ``check`` inspects (no data lost, the right result).
Outcomes:

- ``clean``: refused with a matching message before training started (or, for a result that
  can only be known at run time, ``when="result"``, refused with the last good state kept), or
  accepted with ``check`` satisfied;
- ``unclear``: refused, but by an unexpected exception type or a message that does not match;
- ``late``: refused cleanly, but only after training had started (the traceback passes through
  the training loop);
- ``silent``: accepted where it should be refused, or ``check`` found a wrong result;
- ``lost``: ``check`` found data lost (a run's files overwritten or emptied).

    python tests/hostile_probe.py                  # every case: the counts per class
    python tests/hostile_probe.py --groups api,files --verbose

``tests/test_hostile_probe.py`` runs the quick groups in the default test command and every
group under ``-m slow``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import pickle
import random
import re
import resource
import signal
import subprocess
import sys
import tempfile
import time
import traceback
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from hydra.errors import ConfigCompositionException, MissingConfigException

from kernel_rl.run.rundir import StorageError

ROOT = Path(__file__).resolve().parents[1]
TINY = ["env.batch_size=2", "env.max_steps=30", "eval.episodes=1", "logger.progress=false",
        "plots=false", "algorithm.iterations=1", "eval.every=1"]  # fmt: skip
#: the exceptions a refusal may raise: a config, input or file at fault
REFUSALS = (ValueError, TypeError, FloatingPointError, FileNotFoundError, FileExistsError,
            NotADirectoryError, IsADirectoryError, PermissionError, ConfigCompositionException,
            MissingConfigException, StorageError)  # fmt: skip
#: frames of the training loop: an error raised under one of them came after training started
LOOP = {"train_iteration", "evaluate_iteration", "batch_step", "online_step", "finish"}
LOCK_NAME = ".lock"  # kernel_rl.run.rundir.LOCK: a running process holds it
GROUPS = ("config", "env", "files", "api", "offpolicy", "multirun", "signals")
SLOW = ("multirun", "signals")  # subprocesses of train.py


@dataclass
class Case:
    """One hostile input.

    Attributes:
        group: one of ``GROUPS``.
        name: what is tried.
        act: runs it in a fresh folder; a refusal raises.
        expect: a regex the refusal's message must match (None: the input must be accepted).
        check: after ``act`` (whether or not it raised), a problem found in the folder or the
            result: ``("silent" | "lost", text)``, or None.
        when: ``before`` (refused before training starts) or ``result`` (a run-time result,
            refused with the last good state kept).
    """

    group: str
    name: str
    act: Callable[[Path], Any]
    expect: str | None = None
    check: Callable[[Path, Any], tuple[str, str] | None] | None = None
    when: str = "before"


def classify(case: Case, folder: Path) -> tuple[str, str]:
    """(outcome, detail) of one case run in ``folder``."""
    result: Any = None
    try:
        result = case.act(folder)
    except Exception as err:  # classified below: the probe's point is what was raised
        text = f"{type(err).__name__}: {err}"
        frames = {f.name for f in traceback.extract_tb(err.__traceback__)}
        problem = case.check(folder, err) if case.check else None
        if problem:
            return problem[0], f"{problem[1]} ({text[:200]})"
        if case.expect is None:
            return "unclear", f"accepted input refused: {text[:300]}"
        if not isinstance(err, REFUSALS) or not re.search(case.expect, str(err)):
            return "unclear", text[:300]
        if frames & LOOP and case.when == "before":
            return "late", text[:300]
        return "clean", text[:160]
    problem = case.check(folder, result) if case.check else None
    if problem:
        return problem
    if case.expect is not None:
        return "silent", f"accepted (returned {str(result)[:120]})"
    return "clean", "accepted, checked"


# ---------------------------------------------------------------------------------- helpers
def train_run(*overrides: str, run: str = "run", tiny: bool = True) -> Callable[[Path], Any]:
    """``run()`` on the composed config, its run dir in the case's folder."""

    def act(folder: Path) -> Any:
        from kernel_rl.run.cli import compose_config
        from kernel_rl.run.loop import run as train

        size = TINY if tiny else []
        return train(compose_config([*size, f"run_dir={folder / run}", *overrides]))

    return act


def train_py(folder: Path, *args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    """``python train.py`` with the tiny sizes, in ``folder`` (Hydra's outputs land there)."""
    flags = [a for a in args if a.startswith("-")]  # before the overrides (argparse)
    overrides = [a for a in args if not a.startswith("-")]
    return subprocess.run(
        [sys.executable, str(ROOT / "train.py"), *flags, *TINY, *overrides],
        cwd=folder, capture_output=True, text=True, timeout=timeout,
        env={**os.environ, "HYDRA_FULL_ERROR": "0", "OMP_NUM_THREADS": "1"},
    )  # fmt: skip


def fails(proc: subprocess.CompletedProcess) -> None:
    """Raise the refusal a ``train.py`` process printed (its last error line), if it failed."""
    if proc.returncode != 0:
        lines = [ln for ln in proc.stderr.splitlines() if ln.strip() and "HYDRA_FULL" not in ln]
        raise ValueError(lines[-1] if lines else f"exit {proc.returncode}")


_BASE: dict[str, Path] = {}


def base_run(env: str = "mountain_car") -> Path:
    """A finished tiny run (its checkpoint and config), trained once per process and env."""
    if env not in _BASE:
        from kernel_rl.run.cli import compose_config
        from kernel_rl.run.loop import run as train

        folder = Path(tempfile.mkdtemp(prefix=f"probe_base_{env}_"))
        # the on-policy learner on every env (Pendulum-v1's group picks sac, whose first batch
        # at TINY's size would not reach its learning_starts)
        train(compose_config([*TINY, f"env={env}", "algorithm=batch", f"run_dir={folder}"]))
        _BASE[env] = folder
    return _BASE[env]


def tampered(change: Callable[[dict], Any], what: str = "policy") -> Callable[[Path], Any]:
    """Load the base run's checkpoint (``what``: its policy record, or the whole ``checkpoint``),
    apply ``change`` to it, save it into the case folder and ``load_policy`` it."""

    def act(folder: Path) -> Any:
        from kernel_rl.policy_file import load_policy

        path = write_tampered(folder, change, what)
        return load_policy(path)

    return act


def resign(record: dict) -> dict:
    """``record`` with the checksum of its tensors as they are now: a hostile file carries a
    valid one (its author recomputes it), so that the checks behind it are what is probed."""
    from kernel_rl.policy_file import CHECKSUM, checksum

    record.pop(CHECKSUM, None)
    record[CHECKSUM] = checksum(record)
    return record


def write_tampered(folder: Path, change: Callable[[dict], Any], what: str = "policy") -> Path:
    obj = torch.load(base_run() / "checkpoint.pt", weights_only=False)
    record = obj["policy"] if what == "policy" else obj
    change(record)
    path = folder / ("policy.pt" if what == "policy" else "checkpoint.pt")
    torch.save(resign(record), path)
    return path


def set_in(path: str, value: Any) -> Callable[[dict], None]:
    """A change that sets ``record[a][b]...`` (``path`` "a/b") to ``value``."""

    def change(record: dict) -> None:
        *parents, last = path.split("/")
        node = record
        for p in parents:
            node = node[p]
        node[last] = value(node[last]) if callable(value) else value

    return change


STATE = "state_dict/module.0.module."


def api(fn: Callable[[], Any]) -> Callable[[Path], Any]:
    return lambda folder: fn()


def actor(env: str = "mountain_car"):
    from kernel_rl.policy_file import load_policy

    return load_policy(base_run(env))


def function(**kw):
    from kernel_rl.rkhs.function import RKHSFunction
    from kernel_rl.rkhs.kernels import RBFKernel

    return RKHSFunction(RBFKernel(0.5), **{"input_dim": 2, "output_dim": 1, **kw})


def filled(backend: str = "dense"):
    f = function(capacity=10, backend=backend, atol=1e-4 if backend != "dense" else 0.0)
    g = torch.Generator().manual_seed(0)
    f.add_(torch.rand(5, 2, generator=g), torch.randn(5, 1, generator=g))
    return f


def kernel_sum_call(**kw):
    from kernel_rl.rkhs.kernel_sum import kernel_sum
    from kernel_rl.rkhs.kernels import RBFKernel

    args = {"kernel": RBFKernel(0.5), "centres": torch.rand(50, 2),
            "coefficients": torch.randn(50, 1), "queries": torch.rand(7, 2), **kw}  # fmt: skip
    return kernel_sum(**args)


def make_actor(**kw):
    from kernel_rl.policy import ActionSpace, make_kernel_actor
    from kernel_rl.rkhs.kernels import RBFKernel

    args = {"action_space": ActionSpace("categorical", 3), "observation_dim": 2,
            "kernel": RBFKernel(0.5), **kw}  # fmt: skip
    return make_kernel_actor(**args)


def predict(obs, env: str = "mountain_car"):
    from kernel_rl.policy import predict as predict_

    return predict_(actor(env), obs)


def untouched(run: str = "run") -> Callable[[Path, Any], tuple[str, str] | None]:
    """A check that the run in ``folder / run`` (trained before the case) kept its files."""

    def check(folder: Path, result: Any) -> tuple[str, str] | None:
        saved = folder / f"{run}.snapshot.json"
        if not saved.exists():
            return None
        before = json.loads(saved.read_text())
        now = snapshot(folder / run)
        if now != before:
            changed = sorted(k for k in set(before) | set(now) if before.get(k) != now.get(k))
            return "lost", f"files of the earlier run changed: {changed[:4]}"
        return None

    return check


def snapshot(run_dir: Path) -> dict[str, str]:
    """Every file of a run with its size and modification time."""
    return {
        str(p.relative_to(run_dir)): f"{p.stat().st_size}:{p.stat().st_mtime_ns}"
        for p in sorted(run_dir.rglob("*"))
        if p.is_file()
    }


def after_a_run(act: Callable[[Path], Any], run: str = "run", *first: str):
    """Train a tiny run in ``folder / run`` first (snapshotting its files), then ``act``."""

    def both(folder: Path) -> Any:
        train_run(*first, run=run)(folder)
        (folder / f"{run}.snapshot.json").write_text(json.dumps(snapshot(folder / run)))
        return act(folder)

    return both


# ------------------------------------------------------------------------------------ cases
def config_cases() -> list[Case]:
    from kernel_rl.run.validation import ranges_of

    cases = []
    for key, (lo, hi, lo_in, hi_in) in ranges_of("batch").items():  # just outside each range
        outside = [lo - 1 if lo_in else lo] + ([hi * 2 if hi_in else hi] if hi < math.inf else [])
        for value in outside:
            text = f"{key}={value:g}" if abs(value) < 1e15 else f"{key}={value:.0f}"
            cases.append(Case("config", text, train_run(text), re.escape(key)))
    for key in ("env.batch_size", "algorithm.gamma", "policy.capacity", "eval.episodes",
                "algorithm.step.max_kl", "critic.ridge", "kernel.lengthscale", "seed"):  # fmt: skip
        cases.append(Case("config", f"{key}=abc", train_run(f"{key}=abc"),
                          re.escape(key.split(".")[-1])))  # fmt: skip
    for key in ("policy.head", "policy.normalize", "policy.backend", "algorithm.returns",
                "algorithm.baseline", "algorithm.episodes", "algorithm.direction",
                "algorithm.basis", "algorithm.step", "algorithm.importance", "critic.advantage",
                "eval.objective", "algorithm.name", "critic.name", "compression.name",
                "collector.name", "logger.name"):  # fmt: skip
        cases.append(Case("config", f"{key}=bogus", train_run(f"{key}=bogus"), re.escape(key)))
    for group in ("algorithm", "critic", "kernel", "env", "compression", "experiment"):
        cases.append(Case("config", f"{group}=nope", train_run(f"{group}=nope"), group))
    combos = {
        "+algorithm.gama=0.9": r"algorithm\.gama.*did you mean algorithm\.gamma",
        "+policy.capcity=10": r"policy\.capcity",
        "+foo=1": r"unknown config key foo",
        "+env.bogus=1": r"env\.bogus",
        "+eval.every2=3": r"eval\.every2",
        "algorithm/direction=natural algorithm.basis=samples": "direction=natural",
        "algorithm=online critic=mlp": "algorithm=online",
        "algorithm=online algorithm.reject_worse=true": "reject_worse",
        "algorithm.baseline=critic critic=none": "algorithm.baseline=critic",
        "algorithm.baseline=mean critic=mlp": "algorithm.baseline=mean",
        "compression.budget=3000": "compression.budget=3000 exceeds",
        "policy.backend=tree policy.atol=1e-3 policy.tol=1e-3": "give one tolerance",
        "policy.backend=grid policy.rtol=1e-3": "give one tolerance",
        "policy.backend=grid policy.atol=0 policy.rtol=1.5": "policy.rtol",
        "policy.backend=tree kernel=laplacian kernel._target_=kernel_rl.rkhs.kernels.ScaledKernel": "kernel",
        "compression=none policy.capacity=100": "compression=none keeps every kernel",
        "compression=none algorithm.basis=batch policy.capacity=500 algorithm.iterations=10": "compression=none keeps every kernel",
        "compression=none algorithm.basis=samples algorithm/direction=vanilla "
        "policy.capacity=50": "compression=none keeps every kernel",
        "env=cartpole algorithm.basis=grid": "algorithm.basis=grid",
        "algorithm.basis=grid algorithm.basis_size=2": "algorithm.basis_size=2",
        "env.batch_size=100000 env.max_steps=100000": "GiB",
        "env.batch_size=20000 env.max_steps=5000 algorithm.reuse_batches=100": "GiB",
        "env.batch_size=1": "env.batch_size=1",
        "collector.ray_address=auto collector.ray_num_cpus=2": "ray_num_cpus",
        "kernel._target_=os.system": "kernel._target_",
        "kernel._target_=torch.nn.Linear": "not a kernel_rl.rkhs.kernels.Kernel",
        "kernel._target_=kernel_rl.rkhs.kernels.Nope": "kernel._target_",
        "kernel.lengthscale=[0.1,0.2,0.3]": r"kernel\.lengthscale has 3 values",
        "kernel.lengthscale=fil": "kernel.lengthscale",
        "kernel.lengthscale=-1": "kernel.lengthscale",
        "kernel=matern +kernel.nu=0.7": "nu",
        "+kernel.bogus=1": "kernel",
        "device=cuda": "device=cuda",
        "device=tpu": "device",
        "device=cuda:7": "device=cuda",
        "env.name=nope": "env.name",
        "env.eval_name=nope": "env.eval_name",
        "algorithm.baseline=reference critic=none": "algorithm.baseline=reference",
        "eval.gamma=2": "eval.gamma",
        "threads=-1": "threads",
        "env.max_steps=0": "env.max_steps",
        "policy.mean_bound=-1": "policy.mean_bound",
        # magnitudes that only overflow in training, and keys refused under another name
        "algorithm.entropy_coef=1e300": r"algorithm\.entropy_coef",
        "algorithm/step=constant algorithm.step.eta=1e300": r"algorithm\.step.*eta",
        "algorithm/step=norm algorithm.step.delta=1e300": r"algorithm\.step.*delta",
        "algorithm.gamma=nan": r"^algorithm\.gamma",
        "critic=mlp critic.hidden=[0]": r"critic\.hidden",
        "policy.parametric_hidden=[-5]": r"policy\.parametric_hidden",
    }
    for overrides, expect in combos.items():
        cases.append(Case("config", overrides, train_run(*overrides.split()), expect))
    return cases


def env_cases() -> list[Case]:
    mc = {
        "+env.options.bogus=1": r"env\.options\.bogus",
        "+env.options.batch_size=3": r"env\.options\.batch_size",
        "+env.options.device=cuda": r"env\.options\.device",
        "+env.options.seed=3": r"env\.options\.seed",
        "+env.options.start=bogus": r"env\.options.*start",
        "+env.options.back=bogus": r"env\.options.*back",
        "+env.options.reward=bogus": r"env\.options.*reward",
        "+env.options.num_actions=4": r"env\.options.*num_actions",
        "env.options.shaping=nan": r"env\.options\.shaping",
        "env.options.shaping=-1": r"env\.options.*shaping",
        "env.options.shaping=abc": r"env\.options.*shaping",
        "env.options.shaping=1e300": r"env\.options.*shaping",
        "+env.options.shaping_gamma=2": r"env\.options.*shaping_gamma",
        "+env.options.start_state=[0.1]": r"env\.options.*start_state",
        "+env.options.start_state=[9,9]": r"env\.options.*start_state",
        "+env.options.max_steps=0": r"env\.options.*max_steps",
        "+env.eval_options.strt=fixed": r"env\.eval_options\.strt",
        "+env.eval_options.start=bogus": r"env\.eval_options.*start",
        "+env.options.start_state=abc": r"env\.options.*start_state",
    }
    pf = {
        "env.options.dt=0": r"env\.options.*dt",
        "env.options.dt=1e-9": r"env\.options.*dt must be >= 1e-5",
        "+env.options.sigma_v=1e6": r"env\.options.*sigma_v",
        "+env.options.sigma_v=-1": r"env\.options.*sigma_v",
        "+env.options.noise='false'": r"env\.options\.noise",
        "+env.options.noise=1": r"env\.options\.noise",
        "+env.options.kappa=0": r"env\.options.*kappa",
        "+env.options.v_hat=-0.1": r"env\.options.*v_hat",
        "+env.options.window=1e3": r"env\.options.*window",
        "+env.options.levels=1": r"env\.options.*levels",
        "+env.options.moves=[1,2]": r"env\.options.*moves",
        "+env.options.reward=bogus": r"env\.options.*reward",
        "+env.options.vol_noise=bogus": r"env\.options.*vol_noise",
        "+env.options.initial_volatility=bogus": r"env\.options.*initial_volatility",
        "+env.options.returns_window=-3": r"env\.options.*returns_window",
        "+env.options.mu=nan": r"env\.options\.mu",
        "+env.options.mu=1e300": r"env\.options.*mu",
        "+env.options.returns_window=100000000": r"env\.options.*returns_window",
    }
    gym = {
        "env=cartpole +env.options.bogus=1": "gymnasium could not build CartPole-v1",
        "env=pendulum +env.options.g=abc": r"env\.options",
        "env=cartpole env.name=FrozenLake-v1": "1-D Box observation",
        "env=cartpole env.name=Taxi-v4": "1-D Box observation",
        "env=cartpole env.name=Taxi-v3": r"env\.name.*did you mean Taxi-v4",
        "env=cartpole env.name=Blackjack-v1": "1-D Box observation",
        "env=cartpole env.name=CarRacing-v3": "CarRacing",
        "env=cartpole env.name=LunarLander-v3": "LunarLander",
        "env=pendulum env.eval_name=CartPole-v1": "does not match",
        "env=cartpole env.eval_name=Acrobot-v1": "does not match",
        "env=cartpole env.eval_name=mountain_car": "does not match",
        "env=cartpole +env.eval_options.bogus=2": r"env\.eval_options",
        "env=pendulum env.eval_name=MountainCarContinuous-v0": "does not match",
    }
    cases = [Case("env", o, train_run(*o.split()), e) for o, e in mc.items()]
    cases += [Case("env", f"env=portfolio {o}", train_run("env=portfolio", *o.split()), e)
              for o, e in pf.items()]  # fmt: skip
    cases += [Case("env", o, train_run(*o.split()), e) for o, e in gym.items()]
    return cases


def bomb(folder: Path) -> Any:
    """A 300 kB zip member that inflates to 256 MiB, as a policy file."""
    import zipfile

    from kernel_rl.policy_file import load_policy

    with zipfile.ZipFile(folder / "p.pt", "w", compression=zipfile.ZIP_DEFLATED) as archive:
        archive.writestr("archive/data.pkl", b"\0" * 2**28)
    return load_policy(folder / "p.pt")


def flipped(k: int) -> Callable[[Path], Any]:
    """The base run's checkpoint with one byte flipped at a random offset inside its tensors'
    bytes (seeded by ``k``), loaded."""

    def act(folder: Path) -> Any:
        import random
        import zipfile

        from kernel_rl.policy_file import load_policy

        path = folder / "checkpoint.pt"
        path.write_bytes((base_run() / "checkpoint.pt").read_bytes())
        with zipfile.ZipFile(path) as archive:
            members = [i for i in archive.infolist() if "/data/" in i.filename and i.file_size]
        rng = random.Random(k)
        info = rng.choice(members)
        data = bytearray(path.read_bytes())
        name, extra = (int.from_bytes(data[info.header_offset + o : info.header_offset + o + 2],
                                      "little") for o in (26, 28))  # fmt: skip
        start = info.header_offset + 30 + name + extra
        data[start + rng.randrange(info.file_size)] ^= 1 << rng.randrange(8)
        path.write_bytes(bytes(data))
        return load_policy(path)

    return act


def file_cases() -> list[Case]:
    from kernel_rl.policy_file import load_policy

    def raw(data: Callable[[], bytes], name: str = "policy.pt") -> Callable[[Path], Any]:
        def act(folder: Path) -> Any:
            (folder / name).write_bytes(data())
            return load_policy(folder / name)

        return act

    def good() -> bytes:
        return (base_run() / "checkpoint.pt").read_bytes()

    class Boom:
        def __reduce__(self):
            return (os.system, ("echo pwned",))

    cases = [
        Case(
            "files",
            "a missing path",
            api(lambda: load_policy("/nonexistent/p.pt")),
            "nonexistent|No such file|does not exist",
        ),
        Case("files", "an empty file", raw(lambda: b""), "policy.pt"),
        Case("files", "a truncated checkpoint", raw(lambda: good()[:-9999]), "truncated"),
        Case("files", "random bytes", raw(lambda: os.urandom(4096)), "policy.pt"),
        Case("files", "a text file", raw(lambda: b"hello world\n" * 10), "policy.pt"),
        Case("files", "a pickle that runs code", raw(lambda: pickle.dumps(Boom())), "policy.pt"),
        Case(
            "files",
            "a torch list",
            lambda f: (torch.save([1, 2], f / "p.pt"), load_policy(f / "p.pt")),
            "kernel_rl file",
        ),
        Case(
            "files",
            "a dict without format",
            lambda f: (torch.save({"a": 1}, f / "p.pt"), load_policy(f / "p.pt")),
            "no 'format'",
        ),
        Case(
            "files",
            "a directory without a checkpoint",
            lambda f: load_policy(f),
            "checkpoint|No such file|does not exist",
        ),
        Case(
            "files",
            "a FIFO",
            lambda f: (os.mkfifo(f / "p.pt"), load_policy(f / "p.pt")),
            "not a regular file",
        ),  # fmt: skip
        Case("files", "/dev/zero", api(lambda: load_policy("/dev/zero")), "not a regular file"),
        Case("files", "a decompression bomb", bomb, "decompression bomb"),
        *(
            Case("files", f"a flipped byte at random offset {k}", flipped(k), "checksum|policy.pt")
            for k in range(5)
        ),  # fmt: skip
    ]
    tampers = {
        "format 'other'": (set_in("format", "other"), "format"),
        "capacity 1e13": (set_in("config/capacity", 10**13), "capacity"),
        "capacity -1": (set_in("config/capacity", -1), "capacity"),
        "capacity 2.5": (set_in("config/capacity", 2.5), "capacity"),
        "NaN coefficients": (
            set_in(STATE + "function.coefficients", lambda t: t.fill_(float("nan"))),
            "NaN",
        ),
        "inf centres": (
            set_in(STATE + "function.centres", lambda t: t.fill_(float("inf"))),
            "NaN or inf",
        ),
        "normaliser scale 0": (set_in(STATE + "normalizer.scale", lambda t: t * 0), "scale"),
        "normaliser scale < 0": (set_in(STATE + "normalizer.scale", lambda t: -t), "scale"),
        "a lengthscale buffer of 0": (
            set_in(STATE + "function.kernel.lengthscale", lambda t: t * 0),
            "lengthscale",
        ),
        "normaliser loc NaN": (set_in(STATE + "normalizer.loc", lambda t: t * float("nan")), "loc"),
        "centres of the wrong shape": (
            set_in(STATE + "function.centres", lambda t: t[:, :1]),
            "shape",
        ),
        "coefficients of the wrong shape": (
            set_in(STATE + "function.coefficients", lambda t: t[:10]),
            "coefficients",
        ),
        "a count above the capacity": (
            set_in(STATE + "function.count", lambda t: t * 0 + 10**6),
            "count",
        ),
        "a negative count": (set_in(STATE + "function.count", lambda t: t * 0 - 1), "count"),
        "observation_dim 0": (set_in("config/observation_dim", 0), "observation_dim"),
        "a missing state key": (
            lambda r: r["state_dict"].pop(STATE.split("/")[1] + "normalizer.loc"),
            "loc",
        ),
        "an unknown state key": (set_in(STATE + "bogus", torch.zeros(2)), "bogus"),
        "a non-tensor state": (set_in(STATE + "normalizer.loc", [0.0, 0.0]), "loc"),
        "a kernel of an unknown type": (set_in("config/kernel/type", "os.system"), "kernel"),
        "a negative lengthscale": (set_in("config/kernel/lengthscale", -0.1), "lengthscale"),
        "a head 'bogus'": (set_in("config/head", "bogus"), "head"),
        "an action space of 1 action": (set_in("config/action_space/n", 1), "n must be"),
        "dtype 'bogus'": (set_in("config/dtype", "bogus"), "dtype"),
        "dtype 'int64'": (set_in("config/dtype", "int64"), "dtype"),
        "backend 'bogus'": (set_in("config/backend", "bogus"), "backend"),
        "atol NaN": (set_in("config/atol", float("nan")), "atol"),
        "a missing config key": (lambda r: r["config"].pop("head"), "head"),
        "an action space of 0 actions": (set_in("config/action_space/n", 0), r"policy\.pt.*n"),
        "init_log_std NaN": (set_in("config/init_log_std", float("nan")), "init_log_std"),
    }
    for name, (change, expect) in tampers.items():
        cases.append(Case("files", f"a policy file with {name}", tampered(change), expect))

    def evaluate_on(env: str, *extra: str) -> Callable[[Path], Any]:
        def act(folder: Path) -> Any:
            from kernel_rl.run.builders import make_evaluator
            from kernel_rl.run.cli import compose_config
            from kernel_rl.run.validation import validate

            cfg = validate(
                compose_config(
                    [*TINY, f"env={env}", *extra, f"+checkpoint={base_run()}"], name="evaluate"
                )
            )
            return make_evaluator(cfg)(load_policy(cfg.checkpoint))

        return act

    cases += [
        Case(
            "files",
            "a Mountain Car policy evaluated on CartPole",
            evaluate_on("cartpole"),
            "observation",
        ),
        Case(
            "files",
            "a Mountain Car policy evaluated on Pendulum",
            evaluate_on("pendulum"),
            "action|observation",
        ),
        Case(
            "files",
            "a 2-action Mountain Car policy on 3-action Mountain Car",
            evaluate_on("mountain_car", "+env.options.num_actions=3"),
            "action",
        ),
    ]

    def resume_from(make: Callable[[Path], Path], *extra: str) -> Callable[[Path], Any]:
        return lambda folder: train_run(f"resume={make(folder)}", *extra, run="new")(folder)

    def copy_run(change: Callable[[dict], Any] | None = None) -> Callable[[Path], Path]:
        def make(folder: Path) -> Path:
            import shutil

            target = folder / "old"
            shutil.copytree(base_run(), target)
            if change is not None:
                obj = torch.load(target / "checkpoint.pt", weights_only=False)
                change(obj)
                torch.save(resign(obj), target / "checkpoint.pt")
            return target

        return make

    cases += [
        Case("files", "resume= a missing path", resume_from(lambda f: f / "nope"), "resume"),
        Case(
            "files", "resume= a folder without a checkpoint", resume_from(lambda f: f), "checkpoint"
        ),
        Case(
            "files",
            "resume= a truncated checkpoint",
            resume_from(lambda f: (f / "c.pt").write_bytes(good()[:999]) and f / "c.pt"),
            "truncated",
        ),
        Case(
            "files",
            "resume= a policy file",
            resume_from(lambda f: write_tampered(f, lambda r: None)),
            "checkpoint|policy",
        ),
        Case(
            "files",
            "resume= a checkpoint with NaN coefficients",
            resume_from(
                copy_run(
                    set_in(
                        "policy/" + STATE + "function.coefficients", lambda t: t.fill_(float("nan"))
                    )
                ),
                "resume_allow_changes=true",
            ),
            "NaN",
        ),
        Case(
            "files",
            "resume= a checkpoint with its format and no body",
            resume_from(copy_run(lambda obj: [obj.pop(k) for k in list(obj) if k != "format"])),
            r"checkpoint\.pt.*'policy'",
        ),
        Case(
            "files",
            "resume= with a changed config",
            resume_from(copy_run(), "algorithm.gamma=0.5"),
            "gamma",
        ),
        Case(
            "files",
            "resume= a checkpoint whose state is not a TrainState",
            resume_from(copy_run(set_in("state", {"iteration": "x"}))),
            "state|checkpoint",
        ),
        Case("files", "run_dir= an existing run", after_a_run(train_run()), "resume", untouched()),
        Case(
            "files",
            "run_dir= a run holding only summary.json",
            lambda f: (
                (f / "run").mkdir(),
                (f / "run" / "summary.json").write_text("{}"),
                train_run()(f),
            ),
            "resume",
        ),
        Case(
            "files",
            "run_dir= a file",
            lambda f: ((f / "run").write_text("x"), train_run()(f)),
            "run_dir",
        ),
        Case(
            "files",
            "run_dir= an unwritable place",
            lambda f: train_run("run_dir=/proc/kernel_rl_probe/run", run="unused")(f),
            "run_dir",
        ),
        Case(
            "files",
            "run_dir with checkpoint.pt a folder",
            lambda f: ((f / "run" / "checkpoint.pt").mkdir(parents=True), train_run()(f)),
            "checkpoint.pt",
        ),
    ]
    return cases


def api_cases() -> list[Case]:
    from kernel_rl.policy import ActionSpace
    from kernel_rl.rkhs.kernels import MaternKernel, RBFKernel

    obs = np.zeros(2, dtype=np.float32)
    c: dict[str, tuple[Callable[[], Any], str]] = {
        # predict
        "predict: an observation of the wrong size": (lambda: predict(np.zeros(3)), "shape"),
        "predict: a 3-D batch": (lambda: predict(np.zeros((2, 2, 2))), "shape"),
        "predict: NaN": (lambda: predict(np.array([np.nan, 0.0])), "NaN"),
        "predict: inf": (lambda: predict(np.array([np.inf, 0.0])), "inf"),
        "predict: strings": (lambda: predict(np.array(["a", "b"])), "observation"),
        "predict: objects": (lambda: predict(np.array([object(), object()])), "observation"),
        "predict: complex numbers": (lambda: predict(obs + 1j), "observation"),
        "predict: a scalar": (lambda: predict(1.0), "shape"),
        "predict: None": (lambda: predict(None), "observation"),
        "predict: a meta tensor": (lambda: predict(torch.zeros(2, device="meta")), "meta"),
        "predict: a finite 1e300": (lambda: predict(np.array([1e300, 0.0])), "float32|range"),
        "predict: a dict": (lambda: predict({"observation": obs}), "observation"),
        "predict: not an actor": (
            lambda: __import__("kernel_rl.policy").policy.predict(torch.nn.Linear(2, 2), obs),
            "KernelPolicy|actor",
        ),
        # RKHSFunction
        "RKHSFunction: input_dim 0": (lambda: function(input_dim=0), "input_dim"),
        "RKHSFunction: output_dim -1": (lambda: function(output_dim=-1), "output_dim"),
        "RKHSFunction: input_dim 2.5": (lambda: function(input_dim=2.5), "input_dim"),
        "RKHSFunction: input_dim 'two'": (lambda: function(input_dim="two"), "input_dim"),
        "RKHSFunction: capacity 0": (lambda: function(capacity=0), "capacity"),
        "RKHSFunction: capacity 1e13": (lambda: function(capacity=10**13), "capacity"),
        "RKHSFunction: backend 'bogus'": (lambda: function(backend="bogus"), "backend"),
        "RKHSFunction: atol NaN": (lambda: function(backend="tree", atol=math.nan), "atol"),
        "RKHSFunction: atol -1": (lambda: function(backend="tree", atol=-1.0), "atol"),
        "RKHSFunction: a kernel that is not one": (
            lambda: __import__("kernel_rl").RKHSFunction(torch.nn.Linear(2, 2), 2),
            "kernel",
        ),
        "RKHSFunction: dtype int64": (lambda: function(dtype=torch.int64), "dtype"),
        "RKHSFunction: a device that does not exist": (
            lambda: function(device="cuda:3"),
            "device|CUDA|cuda",
        ),
        "f(y): y of the wrong size": (lambda: filled()(torch.zeros(4, 3)), "d=2"),
        "f(y): y with NaN": (lambda: filled()(torch.full((4, 2), math.nan)), "NaN"),
        "f(y): y with NaN, grid backend": (
            lambda: filled("grid")(torch.full((4, 2), math.nan)),
            "NaN",
        ),
        "f(y): y a numpy array": (lambda: filled()(np.zeros((4, 2))), "Tensor|tensor"),
        "f(y): complex y": (
            lambda: filled()(torch.zeros(4, 2, dtype=torch.complex64)),
            "complex|dtype|real",
        ),
        "f(y): a 0-d y": (lambda: filled()(torch.tensor(1.0)), "d=2|shape"),
        "f.add_: NaN coefficients": (
            lambda: filled().add_(torch.zeros(1, 2), torch.full((1, 1), math.nan)),
            "NaN",
        ),
        "f.add_: beyond the capacity": (
            lambda: filled().add_(torch.zeros(6, 2), torch.zeros(6, 1)),
            "capacity",
        ),
        "f.add_: centres of the wrong shape": (
            lambda: filled().add_(torch.zeros(1, 3), torch.zeros(1, 1)),
            "centres",
        ),
        "f.assign_: coefficients of the wrong shape": (
            lambda: filled().assign_(torch.zeros(2, 2), torch.zeros(3, 1)),
            "coefficients",
        ),
        "f.inner: not a function": (lambda: filled().inner(torch.zeros(2)), "RKHSFunction"),
        # kernel_sum
        "kernel_sum: a NaN weight, grid": (
            lambda: kernel_sum_call(
                coefficients=torch.full((50, 1), math.nan), backend="grid", atol=1e-4
            ),
            "finite",
        ),
        "kernel_sum: a NaN query, grid": (
            lambda: kernel_sum_call(
                queries=torch.full((7, 2), math.nan), backend="grid", atol=1e-4
            ),
            "finite",
        ),
        "kernel_sum: dimensions that differ": (
            lambda: kernel_sum_call(queries=torch.rand(7, 3)),
            "queries|dimension|d",
        ),
        "kernel_sum: coefficients of the wrong length": (
            lambda: kernel_sum_call(coefficients=torch.randn(49, 1)),
            "coefficients",
        ),
        "kernel_sum: backend 'bogus'": (lambda: kernel_sum_call(backend="bogus"), "backend"),
        "kernel_sum: tol -1": (lambda: kernel_sum_call(backend="tree", tol=-1.0), "tol"),
        "kernel_sum: 1-D centres": (lambda: kernel_sum_call(centres=torch.rand(50)), "centres"),
        "kernel_sum: numpy centres": (
            lambda: kernel_sum_call(centres=np.zeros((50, 2))),
            "Tensor|tensor",
        ),
        # make_kernel_actor
        "make_kernel_actor: observation_dim 0": (
            lambda: make_actor(observation_dim=0),
            "input_dim|observation_dim",
        ),
        "make_kernel_actor: observation_dim 2.5": (
            lambda: make_actor(observation_dim=2.5),
            "input_dim|observation_dim",
        ),
        "make_kernel_actor: capacity 0": (lambda: make_actor(capacity=0), "capacity"),
        "make_kernel_actor: head 'bogus'": (lambda: make_actor(head="bogus"), "head"),
        "make_kernel_actor: sigmoid for 3 actions": (lambda: make_actor(head="sigmoid"), "head"),
        "make_kernel_actor: gaussian for discrete actions": (
            lambda: make_actor(head="gaussian"),
            "head",
        ),
        "make_kernel_actor: init_log_std NaN": (
            lambda: make_actor(init_log_std=math.nan),
            "init_log_std",
        ),
        "make_kernel_actor: mean_bound -1": (
            lambda: make_actor(
                action_space=ActionSpace("box", 1, (-1.0,), (1.0,)), mean_bound=-1.0
            ),
            "mean_bound",
        ),
        "make_kernel_actor: a kernel that is not one": (lambda: make_actor(kernel="rbf"), "kernel"),
        "make_kernel_actor: an action space of the wrong type": (
            lambda: make_actor(action_space="discrete"),
            "action_space|spec",
        ),
        "make_kernel_actor: a parametric part of the wrong output size": (
            lambda: make_actor(parametric=torch.nn.Linear(2, 7))(
                __import__("tensordict").TensorDict({"observation": torch.zeros(3, 2)}, [3])
            ),
            "parametric",
        ),
        "make_kernel_actor: a kernel of another dimension": (
            lambda: make_actor(kernel=RBFKernel([0.1, 0.2, 0.3])),
            "d=",
        ),
        "make_kernel_actor: observation_key 3": (
            lambda: make_actor(observation_key=3),
            "observation_key",
        ),
        # kernels and spaces
        "RBFKernel: lengthscale -1": (lambda: RBFKernel(-1.0), "lengthscale"),
        "RBFKernel: lengthscale 0": (lambda: RBFKernel(0.0), "lengthscale"),
        "RBFKernel: lengthscale NaN": (lambda: RBFKernel(math.nan), "lengthscale"),
        "MaternKernel: nu 0.7": (lambda: MaternKernel(0.5, nu=0.7), "nu"),
        "kernel: inputs of different d": (
            lambda: RBFKernel(0.5)(torch.zeros(2, 2), torch.zeros(2, 3)),
            "d=",
        ),
        "ActionSpace: encoding 'bogus'": (lambda: ActionSpace("bogus", 2), "encoding"),
        "ActionSpace: a box with low > high": (
            lambda: ActionSpace("box", 1, (1.0,), (-1.0,)),
            "low",
        ),
        "ActionSpace: 1 discrete action": (lambda: ActionSpace("categorical", 1), "n must"),
    }
    out = [Case("api", name, api(fn), expect) for name, (fn, expect) in c.items()]

    def empty(folder: Path, result: Any) -> tuple[str, str] | None:
        ok = isinstance(result, np.ndarray) and result.shape == (0,)
        return None if ok else ("silent", f"an empty batch gave {result!r}")

    def action_in(n: int) -> Callable[[Path, Any], tuple[str, str] | None]:
        def check(folder: Path, result: Any) -> tuple[str, str] | None:
            ok = isinstance(result, int) and 0 <= result < n
            return None if ok else ("silent", f"expected an action in [0, {n}), got {result!r}")

        return check

    out += [
        Case("api", "predict: an empty batch", api(lambda: predict(np.zeros((0, 2)))), None, empty),
        Case("api", "predict: a list", api(lambda: predict([-0.5, 0.0])), None, action_in(2)),
        Case(
            "api",
            "predict: int64 observations",
            api(lambda: predict(np.array([0, 0]))),
            None,
            action_in(2),
        ),
        Case(
            "api",
            "predict: a torch tensor",
            api(lambda: predict(torch.tensor([-0.5, 0.0]))),
            None,
            action_in(2),
        ),
    ]

    def save_onto_a_directory(folder: Path) -> Any:
        from kernel_rl.policy_file import save_policy

        (folder / "policy.pt").mkdir()
        return save_policy(actor(), folder / "policy.pt")

    def evaluate(*overrides: str) -> Callable[[Path], Any]:
        def act(folder: Path) -> Any:
            return fails(subprocess.run(
                [sys.executable, "-m", "kernel_rl.evaluate", *overrides,
                 "eval.episodes=1", f"hydra.run.dir={folder}"],
                cwd=folder, capture_output=True, text=True, timeout=300))  # fmt: skip

        return act

    out += [
        Case(
            "api", "save_policy onto a directory", save_onto_a_directory, r"policy\.pt.*directory"
        ),
        Case("api", "evaluate without checkpoint=", evaluate(), "checkpoint="),
        Case(
            "api",
            "evaluate with policy.backend and policy.atol",
            lambda f: evaluate(
                f"checkpoint={base_run()}", "policy.backend=tree", "policy.atol=0.1"
            )(f),  # fmt: skip
            r"policy\.backend",
        ),
        Case(
            "api",
            "evaluate with a training key",
            lambda f: evaluate(f"checkpoint={base_run()}", "critic.ridge=0.5")(f),
            r"critic\.ridge",
        ),
    ]
    return out


def multirun_cases() -> list[Case]:
    def rerun_sweep(folder: Path) -> Any:
        fails(train_py(folder, "-m", "seed=0,1", f"run_dir={folder}/sweep"))
        return fails(train_py(folder, "-m", "seed=0,1", f"run_dir={folder}/sweep"))

    def sweep_intact(folder: Path, result: Any) -> tuple[str, str] | None:
        runs = [folder / "sweep" / str(i) for i in (0, 1)]
        for r in runs:
            if not (r / "checkpoint.pt").is_file():
                return "lost", f"{r} has no checkpoint"
        return None

    def concurrent(folder: Path) -> Any:
        procs = [subprocess.Popen(
            [sys.executable, str(ROOT / "train.py"), *TINY, f"seed={s}"], cwd=folder,
            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
            env={**os.environ, "OMP_NUM_THREADS": "1"}) for s in range(3)]  # fmt: skip
        codes = [p.wait(timeout=300) for p in procs]
        return codes

    def three_dirs(folder: Path, codes: Any) -> tuple[str, str] | None:
        configs = [
            c for c in (folder / "outputs").rglob("config.yaml") if c.parent.name != ".hydra"
        ]
        seeds = sorted(int(re.search(r"^seed: (\d+)", c.read_text(), re.M).group(1))
                       for c in configs)  # fmt: skip
        if seeds != [0, 1, 2] or codes != [0, 0, 0]:
            return "lost", f"3 runs started together: exit codes {codes}, seeds found {seeds}"
        return None

    def sweep_with_a_bad_job(folder: Path) -> Any:
        return fails(train_py(folder, "-m", "algorithm.gamma=0.9,7", f"run_dir={folder}/s"))

    def occupied_second_dir(folder: Path) -> Any:
        train_run(run="s/1")(folder)
        return fails(train_py(folder, "-m", "seed=0,1", f"run_dir={folder}/s"))

    def bad_job_first(folder: Path, result: Any) -> tuple[str, str] | None:
        if (folder / "s" / "0" / "checkpoint.pt").exists():
            return "late", "the sweep trained its first job before refusing the second"
        return None

    def two_into_one(folder: Path) -> Any:
        """A second train.py into the run_dir of one still training."""
        run_dir = folder / "run"
        first = subprocess.Popen(
            [sys.executable, str(ROOT / "train.py"), *TINY, "algorithm.iterations=400",
             f"run_dir={run_dir}"], cwd=folder, stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL, env={**os.environ, "OMP_NUM_THREADS": "1"})  # fmt: skip
        try:
            deadline = time.time() + 60
            while not (run_dir / LOCK_NAME).exists() and time.time() < deadline:
                time.sleep(0.02)
            return fails(train_py(folder, f"run_dir={run_dir}", "seed=5"))
        finally:
            first.terminate()
            first.wait(timeout=120)

    def first_intact(folder: Path, result: Any) -> tuple[str, str] | None:
        config = folder / "run" / "config.yaml"
        if config.exists() and "seed: 5" in config.read_text():
            return "lost", "the second run wrote into the first one's directory"
        return None

    return [
        Case(
            "multirun",
            "-m across envs with an option only one takes",
            lambda f: fails(
                train_py(
                    f,
                    "-m",
                    "env=portfolio,mountain_car",
                    "++env.options.noise=false",
                    f"run_dir={f}/s",
                )
            ),
            r"sweep job 1 .*env\.options\.noise",
        ),
        Case(
            "multirun",
            "-m with run_dir a file",
            lambda f: (
                (f / "s").write_text("x"),
                fails(train_py(f, "-m", "seed=0,1", f"run_dir={f}/s")),
            ),
            "run_dir",
        ),
        Case(
            "multirun",
            "a second train.py into a running run's run_dir",
            two_into_one,
            "in use by another running process|already holds a run",
            first_intact,
        ),
        Case("multirun", "-m seed=0,1 run_dir=X, twice", rerun_sweep, "resume", sweep_intact),
        Case("multirun", "3 train.py started in the same second", concurrent, None, three_dirs),
        Case(
            "multirun",
            "-m with a bad value in the second job",
            sweep_with_a_bad_job,
            "algorithm.gamma",
            bad_job_first,
        ),
        Case(
            "multirun",
            "-m with an unknown key",
            lambda f: fails(train_py(f, "-m", "seed=0,1", "+algorithm.gama=0.9", f"run_dir={f}/s")),
            "algorithm.gama",
        ),
        Case(
            "multirun",
            "-m with an overflowing env option in the second job",
            lambda f: fails(train_py(f, "-m", "env.options.shaping=0,1e300", f"run_dir={f}/s")),
            "shaping",
            bad_job_first,
        ),
        Case(
            "multirun",
            "-m whose second job's run dir holds a run",
            occupied_second_dir,
            r"s/1 already holds a run",
            bad_job_first,
        ),
    ]


def signal_cases() -> list[Case]:
    def signalled(sig: int, after: str, *args: str) -> Callable[[Path], Any]:
        """Start a longer run, send ``sig`` once ``after`` appears in its folder, wait."""

        def act(folder: Path) -> Any:
            run_dir = folder / "run"
            proc = subprocess.Popen(
                [sys.executable, str(ROOT / "train.py"), *TINY, "algorithm.iterations=400",
                 "checkpoint_every=1", f"run_dir={run_dir}", *args],
                cwd=folder, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                env={**os.environ, "OMP_NUM_THREADS": "1"})  # fmt: skip
            deadline = time.time() + 120
            while not (run_dir / after).exists() and time.time() < deadline:
                time.sleep(0.05)
            proc.send_signal(sig)
            proc.wait(timeout=120)
            return proc.returncode

        return act

    def resumable(folder: Path, code: Any) -> tuple[str, str] | None:
        from kernel_rl.run.checkpoint import load_checkpoint

        run_dir = folder / "run"
        try:
            load_checkpoint(run_dir)
        except Exception as err:
            return "lost", f"no loadable checkpoint after the signal: {err}"
        summary = run_dir / "summary.json"
        if summary.exists() and not json.loads(summary.read_text()).get("interrupted"):
            return "silent", "the summary of an interrupted run does not say so"
        return None  # (iteration 0: the checkpoint written before training, a fresh start)

    def twice(folder: Path, sig: int = signal.SIGTERM) -> Any:
        """Two signals a moment apart: the second must not cut the checkpoint's write."""
        run_dir = folder / "run"
        proc = subprocess.Popen(
            [sys.executable, str(ROOT / "train.py"), *TINY, "algorithm.iterations=400",
             "checkpoint_every=1", f"run_dir={run_dir}"],
            cwd=folder, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
            env={**os.environ, "OMP_NUM_THREADS": "1"})  # fmt: skip
        deadline = time.time() + 120
        while not (run_dir / "checkpoint.pt").exists() and time.time() < deadline:
            time.sleep(0.05)
        proc.send_signal(sig)
        time.sleep(0.05)
        proc.send_signal(sig)
        return proc.wait(timeout=120)

    def resumes_on(folder: Path, code: Any) -> tuple[str, str] | None:
        problem = resumable(folder, code)
        if problem:
            return problem
        try:
            train_run("resume=" + str(folder / "run"), "algorithm.iterations=20",
                      run="run")(folder)  # fmt: skip
        except Exception as err:
            return "lost", f"the interrupted run does not resume: {err}"
        return None

    return [
        Case("signals", "SIGTERM twice", twice, None, resumes_on),
        Case(
            "signals",
            "SIGINT twice (a double Ctrl-C)",
            lambda f: twice(f, signal.SIGINT),
            None,
            resumes_on,
        ),  # fmt: skip
        Case(
            "signals",
            "SIGTERM during training",
            signalled(signal.SIGTERM, "checkpoint.pt"),
            None,
            resumable,
        ),
        Case(
            "signals",
            "SIGINT during training",
            signalled(signal.SIGINT, "checkpoint.pt"),
            None,
            resumable,
        ),
        Case(
            "signals",
            "SIGKILL during training",
            signalled(signal.SIGKILL, "checkpoint.pt"),
            None,
            resumes_on,
        ),
        *(
            Case("signals", f"SIGKILL at a random moment ({k})", killed_at(k), None, goes_on())
            for k in range(KILLS)
        ),
        *(
            Case(
                "signals",
                f"SIGKILL of a memmap SAC run at a random moment ({k})",
                killed_at(k, MEMMAP_KILLED),
                None,
                goes_on(MEMMAP_KILLED),
            )  # fmt: skip
            for k in range(KILLS)
        ),
        *(
            [
                Case(
                    "signals",
                    "a full file system (a tmpfs) while the memmap replay store grows",
                    replay_on_a_full_disk,
                    r"run_dir=.*no space left.*replay.*resume=",
                    replay_kept_and_resumed,
                    when="result",
                )
            ]
            if can_mount()
            else []
        ),  # fmt: skip
        Case(
            "signals",
            "a file-size limit (RLIMIT_FSIZE) hit mid-run",
            size_limited,
            r"run_dir=.*size limit.*resume=",
            kept_and_resumed,
        ),
        *(
            [
                Case(
                    "signals",
                    "a full file system (a 160 KB tmpfs) mid-run",
                    on_a_full_disk,
                    r"run_dir=.*no space left.*resume=",
                    kept_and_resumed,
                ),
                Case(
                    "signals",
                    "a run dir on a read-only file system",
                    on_a_read_only_disk,
                    r"run_dir=.*(read-only|not a writable)",
                ),
            ]
            if can_mount()
            else []
        ),
    ]


def can_mount() -> bool:
    """Whether this process may mount a tmpfs (root on Linux, outside most containers)."""
    if sys.platform != "linux":
        return False
    with tempfile.TemporaryDirectory() as where:
        made = subprocess.run(
            ["mount", "-t", "tmpfs", "-o", "size=64k", "tmpfs", where], capture_output=True
        )
        if made.returncode != 0:
            return False
        subprocess.run(["umount", where], check=True)
    return True


def on_a_read_only_disk(folder: Path) -> Any:
    """A run into a read-only file system (a tmpfs mounted ro; a mount with writers open
    cannot be made read-only mid-run, so this is the fresh run's check)."""
    disk = folder / "disk"
    disk.mkdir()
    subprocess.run(["mount", "-t", "tmpfs", "-o", "size=64k,ro", "tmpfs", str(disk)], check=True)
    try:
        return fails(train_py(folder, f"run_dir={disk / 'run'}"))
    finally:
        subprocess.run(["umount", str(disk)], check=True)


def on_a_full_disk(folder: Path) -> Any:
    """A run on a 160 KB tmpfs: its first checkpoints fit, a later one (written beside the
    previous one until it is renamed into place) does not. What the run left is copied off the
    disk into ``folder / "run"`` for the check."""
    import shutil

    disk = folder / "disk"
    disk.mkdir()
    subprocess.run(["mount", "-t", "tmpfs", "-o", "size=160k", "tmpfs", str(disk)], check=True)
    try:
        return fails(
            train_py(
                folder, "algorithm.iterations=30", "checkpoint_every=1", f"run_dir={disk / 'run'}"
            )
        )
    finally:
        shutil.copytree(disk / "run", folder / "run", ignore=shutil.ignore_patterns(".lock"))
        subprocess.run(["umount", str(disk)], check=True)


#: kills at random moments in ``signal_cases``
KILLS = 10
#: a tiny SAC run (on Pendulum-v1 with TINY's sizes: 60 env steps per iteration)
SAC = ("algorithm=sac", "env=pendulum", "algorithm.learning_starts=40", "algorithm.batch_size=32",
       "algorithm.basis_size=16", "algorithm.hidden=[8]", "algorithm.refresh_every=200")  # fmt: skip
#: a memmap SAC run that random kills interrupt: about 18 s, so a kill in its first 12 s lands
#: in the imports, the build, the replay files' creation, a checkpoint's write or any iteration
MEMMAP_KILLED = (*SAC, "algorithm.memmap=true", "algorithm.buffer_size=20000",
                 "algorithm.iterations=40", "checkpoint_every=1")  # fmt: skip
#: the run a random kill interrupts: long enough that a kill lands anywhere from the imports to
#: the last checkpoint
KILLED_RUN = ("algorithm.iterations=6", "checkpoint_every=1")


def killed_at(k: int, args: tuple[str, ...] = KILLED_RUN) -> Callable[[Path], Any]:
    """SIGKILL a run of ``args`` at a moment drawn (seeded by ``k``) from its first 12 s: the
    imports, the build, the first checkpoint's write or any iteration."""

    def act(folder: Path) -> float:
        delay = random.Random(k).uniform(0, 12)
        proc = subprocess.Popen(
            [sys.executable, str(ROOT / "train.py"), *TINY, *args, f"run_dir={folder / 'run'}"],
            cwd=folder, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
            env={**os.environ, "OMP_NUM_THREADS": "1"})  # fmt: skip
        time.sleep(delay)
        proc.kill()
        proc.wait(timeout=60)
        return delay

    return act


#: the uninterrupted runs that killed ones are compared with, trained once per process
_UNINTERRUPTED: dict[tuple[str, ...], Path] = {}


def uninterrupted(args: tuple[str, ...]) -> Path:
    """The run directory of an uninterrupted run of ``args`` (trained once per process)."""
    if args not in _UNINTERRUPTED:
        folder = Path(tempfile.mkdtemp(prefix="probe_full_"))
        full = train_py(folder, *args, f"run_dir={folder / 'full'}")
        if full.returncode != 0:
            raise RuntimeError(f"the uninterrupted run failed: {full.stderr[-300:]}")
        _UNINTERRUPTED[args] = folder / "full"
    return _UNINTERRUPTED[args]


def goes_on(args: tuple[str, ...] = KILLED_RUN) -> Callable[[Path, Any], tuple[str, str] | None]:
    """A check: the killed run of ``args`` goes on, resumed (or started afresh where nothing was
    written), and ends with the policy of an uninterrupted run, bit for bit."""

    def check(folder: Path, delay: Any) -> tuple[str, str] | None:
        return went_on(folder, delay, args)

    return check


def went_on(folder: Path, delay: Any, args: tuple[str, ...]) -> tuple[str, str] | None:
    run_dir = folder / "run"
    started = (run_dir / "config.yaml").exists() or (run_dir / "checkpoint.pt").exists()
    proc = train_py(folder, *args, f"run_dir={run_dir}",
                    *([f"resume={run_dir}"] if started else []))  # fmt: skip
    if proc.returncode != 0:
        last = (proc.stderr.strip().splitlines() or ["?"])[-1]
        return "lost", f"killed at {delay:.2f} s, the run cannot go on: {last}"
    try:
        full = uninterrupted(args)
    except RuntimeError as err:
        return "lost", str(err)
    if not same_policy(run_dir, full):
        return (
            "lost",
            f"killed at {delay:.2f} s and resumed, the policy differs from an uninterrupted run",
        )
    return None


def size_limited(folder: Path) -> Any:
    """A run whose process may write no file beyond its first iteration's checkpoint and 300
    bytes (ulimit -f): the history of later iterations makes a later checkpoint larger."""
    sized = folder / "sized"
    fails(train_py(folder, "algorithm.iterations=1", "checkpoint_every=1", f"run_dir={sized}"))
    limit = (sized / "checkpoint.pt").stat().st_size + 300

    def limited() -> None:
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

    return fails(subprocess.run(
        [sys.executable, str(ROOT / "train.py"), *TINY, "algorithm.iterations=30",
         "checkpoint_every=1", f"run_dir={folder / 'run'}"],
        cwd=folder, capture_output=True, text=True, timeout=300, preexec_fn=limited,
        env={**os.environ, "OMP_NUM_THREADS": "1"}))  # fmt: skip


def kept_and_resumed(folder: Path, err: Any) -> tuple[str, str] | None:
    """After the fault, the last good checkpoint loads, and the run resumes without the limit."""
    from kernel_rl.run.checkpoint import load_checkpoint

    try:
        load_checkpoint(folder / "run")
    except Exception as problem:
        return "lost", f"no good checkpoint after the fault: {problem}"
    proc = train_py(folder, "algorithm.iterations=30", "checkpoint_every=1",
                    f"run_dir={folder / 'run'}", f"resume={folder / 'run'}")  # fmt: skip
    if proc.returncode != 0:
        return "lost", f"the run does not resume once the limit is gone: {proc.stderr[-300:]}"
    return None


def replay_on_a_full_disk(folder: Path) -> Any:
    """A memmap SAC run on a 1 MB tmpfs: its checkpoint fits, the replay store's files (200,000
    rows, 6.8 MB) do not. What the run left is copied off the disk into ``folder / "run"``."""
    import shutil

    disk = folder / "disk"
    disk.mkdir()
    subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(disk)], check=True)
    try:
        return fails(train_py(folder, *SAC, "algorithm.memmap=true", "algorithm.buffer_size=200000",
                              "algorithm.iterations=2", f"run_dir={disk / 'run'}"))  # fmt: skip
    finally:
        shutil.copytree(disk / "run", folder / "run", ignore=shutil.ignore_patterns(".lock"))
        subprocess.run(["umount", str(disk)], check=True)


def replay_kept_and_resumed(folder: Path, err: Any) -> tuple[str, str] | None:
    """After the full disk, the last checkpoint loads and the run resumes off that disk."""
    from kernel_rl.run.checkpoint import load_checkpoint

    try:
        load_checkpoint(folder / "run")
    except Exception as problem:
        return "lost", f"no good checkpoint after the fault: {problem}"
    proc = train_py(folder, *SAC, "algorithm.memmap=true", "algorithm.buffer_size=200000",
                    "algorithm.iterations=2", f"run_dir={folder / 'run'}",
                    f"resume={folder / 'run'}")  # fmt: skip
    if proc.returncode != 0:
        return "lost", f"the run does not resume once the disk has room: {proc.stderr[-300:]}"
    return None


# ------------------------------------------------------------------------ off-policy learners
def sac_run(*overrides: str, run: str = "run") -> Callable[[Path], Any]:
    return train_run(*SAC, *overrides, run=run)


def killed_in_its_first_iteration(folder: Path) -> None:
    """A memmap SAC run stopped inside its first update, after the replay files were made and
    its rows written, before any checkpoint counted them (the one of iteration 0 is on disk),
    as a kill there leaves it."""
    from kernel_rl.run.cli import compose_config
    from kernel_rl.run.learners.offpolicy import OffPolicyLearner
    from kernel_rl.run.loop import run as train

    update = OffPolicyLearner.update

    def killed(self: Any, batch: Any, iteration: int) -> Any:
        update(self, batch, iteration)
        raise KeyboardInterrupt

    cfg = compose_config([*TINY, *SAC, "algorithm.memmap=true", "algorithm.buffer_size=2000",
                          "algorithm.iterations=3", f"run_dir={folder / 'run'}"])  # fmt: skip
    OffPolicyLearner.update = killed  # type: ignore[method-assign]
    try:
        train(cfg)
    except KeyboardInterrupt:
        return
    finally:
        OffPolicyLearner.update = update  # type: ignore[method-assign]
    raise AssertionError("the run was not stopped")


def same_policy(a: Path, b: Path) -> bool:
    from kernel_rl.policy_file import load_policy

    x, y = (load_policy(d).state_dict() for d in (a, b))
    return x.keys() == y.keys() and all(torch.equal(x[k], y[k]) for k in x)


def resumes_as_uninterrupted(*extra: str) -> Callable[[Path, Any], tuple[str, str] | None]:
    """A check: the run in ``folder / "run"`` resumes (in place) to 3 iterations and ends with
    the policy of an uninterrupted memmap run of 3."""

    def check(folder: Path, result: Any) -> tuple[str, str] | None:
        memmap = ("algorithm.memmap=true", "algorithm.buffer_size=2000", "algorithm.iterations=3")
        run_dir = folder / "run"
        try:
            sac_run(*memmap, *extra, f"resume={run_dir}")(folder)
        except Exception as err:
            return "lost", f"the run does not resume: {type(err).__name__}: {err}"
        sac_run(*memmap, run="full")(folder)
        if not same_policy(run_dir, folder / "full"):
            return "lost", "resumed, the policy differs from an uninterrupted run"
        return None

    return check


def memmap_then(change: Callable[[Path], Any], iterations: int = 2) -> Callable[[Path], Any]:
    """A memmap SAC run of ``iterations`` in ``folder / "run"``, then ``change(folder)``."""

    def act(folder: Path) -> Any:
        sac_run("algorithm.memmap=true", "algorithm.buffer_size=2000",
                f"algorithm.iterations={iterations}")(folder)  # fmt: skip
        return change(folder)

    return act


def resume_memmap(folder: Path, *extra: str, run: str = "run") -> Any:
    return sac_run("algorithm.memmap=true", "algorithm.buffer_size=2000", "algorithm.iterations=3",
                   f"resume={folder / run}", *extra, run=run)(folder)  # fmt: skip


def flip_replay_bits(folder: Path) -> Any:
    """16 random bits of the counted rows of ``replay/next/reward.memmap`` flipped, resumed."""
    reward = folder / "run" / "replay" / "next" / "reward.memmap"
    data = bytearray(reward.read_bytes())
    rng = random.Random(0)
    for _ in range(16):
        data[rng.randrange(4 * 120)] ^= 1 << rng.randrange(8)  # rows 0-119 of 120 counted
    reward.write_bytes(bytes(data))
    return resume_memmap(folder)


def flip_plain_bit(folder: Path, k: int) -> Any:
    """One bit flipped at a random offset (seeded by ``k``) of the checkpoint's pickled plain
    data (``data.pkl``: counters, config, history), then resumed. Offsets are drawn until the
    flip damages the data (a value, a key or the pickle itself): a flip of a memo index that
    nothing reads back, or of a tensor's device name (``map_location`` overrides it), leaves
    every value as it was, which is no damage to refuse."""
    import zipfile

    from kernel_rl.policy_file import checksum

    path = folder / "run" / "checkpoint.pt"
    original = path.read_bytes()
    with zipfile.ZipFile(path) as archive:
        info = next(i for i in archive.infolist() if i.filename.endswith("data.pkl"))
    name, extra = (int.from_bytes(original[info.header_offset + o : info.header_offset + o + 2],
                                  "little") for o in (26, 28))  # fmt: skip
    start = info.header_offset + 30 + name + extra

    def values() -> str:  # read as kernel_rl reads it (map_location: a tensor's saved device
        # name is not read, so a flip there damages nothing)
        return checksum(torch.load(path, map_location="cpu", weights_only=True))

    intact = values()
    rng = random.Random(k)
    while True:
        data = bytearray(original)
        offset = rng.randrange(info.file_size)
        data[start + offset] ^= 1 << rng.randrange(8)
        path.write_bytes(bytes(data))
        try:
            damaged = values() != intact
        except Exception:  # the pickle itself broken
            damaged = True
        if damaged:
            break
    return resume_memmap(folder)


def set_carry(folder: Path) -> Any:
    """``counters.carry`` 0.0 -> 2.0 in the checkpoint, its checksum left as written."""
    from kernel_rl.policy_file import CHECKSUM

    path = folder / "run" / "checkpoint.pt"
    obj = torch.load(path, weights_only=True)
    obj["learner"]["counters"]["carry"] = 2.0
    assert CHECKSUM in obj
    torch.save(obj, path)
    return resume_memmap(folder)


def predict_on_an_empty_box_batch(folder: Path) -> Any:
    from kernel_rl.policy import predict as predict_
    from kernel_rl.policy_file import load_policy

    sac_run()(folder)
    return predict_(load_policy(folder / "run"), np.zeros((0, 3), np.float32))


def online_resumes_exactly(folder: Path) -> Any:
    """``algorithm=online debug=tiny seed=5``: 4 iterations, and 2 + a resume to 4."""
    base = ("debug=tiny", "algorithm=online", "seed=5")
    train_run(*base, "algorithm.iterations=4", run="full", tiny=False)(folder)
    train_run(*base, "algorithm.iterations=2", run="half", tiny=False)(folder)
    train_run(*base, "algorithm.iterations=4", f"resume={folder / 'half'}", run="half",
              tiny=False)(folder)  # fmt: skip
    return same_policy(folder / "half", folder / "full")


def evaluate_by_env_name(folder: Path) -> Any:
    """``python -m kernel_rl.evaluate checkpoint=<a Pendulum run> env.name=Pendulum-v1``."""
    sac_run()(folder)
    return fails(subprocess.run(
        [sys.executable, "-m", "kernel_rl.evaluate", f"checkpoint={folder / 'run'}",
         "env.name=Pendulum-v1", "eval.episodes=1", f"hydra.run.dir={folder}"],
        cwd=folder, capture_output=True, text=True, timeout=300))  # fmt: skip


def offpolicy_cases() -> list[Case]:
    """The replay store's faults, integrity and no-op budgets, resume changes across learners
    and storages, and the small ones ([faults])."""
    refused = {
        "learning_starts beyond the run's env steps": (
            ("algorithm.learning_starts=1000000",), r"never reach algorithm\.learning_starts"),
        "a utd that gives no gradient step": (("algorithm.utd=1e-9",), r"algorithm\.utd"),
        "target_entropy 1e30": (("algorithm.target_entropy=1e30",), r"algorithm\.target_entropy"),
        "target_entropy 1e300": (("algorithm.target_entropy=1e300",),
                                 r"algorithm\.target_entropy"),
        "target_entropy true": (("algorithm.target_entropy=true",), r"algorithm\.target_entropy"),
        "target_entropy a string": (("algorithm.target_entropy=high",),
                                    r"algorithm\.target_entropy"),
        "memmap below the run's env steps": (
            ("algorithm.memmap=true", "algorithm.buffer_size=100", "algorithm.iterations=3"),
            r"algorithm\.buffer_size"),
    }  # fmt: skip
    out = [Case("offpolicy", name, sac_run(*o), e) for name, (o, e) in refused.items()]

    def replay_a_file(folder: Path) -> Any:
        (folder / "run").mkdir()
        (folder / "run" / "replay").write_text("a file")
        return sac_run("algorithm.memmap=true", "algorithm.buffer_size=2000")(folder)

    def moved(folder: Path) -> Any:
        (folder / "run").rename(folder / "moved")
        return resume_memmap(folder, run="moved")

    def moved_same(folder: Path, result: Any) -> tuple[str, str] | None:
        sac_run("algorithm.memmap=true", "algorithm.buffer_size=2000", "algorithm.iterations=3",
                run="full")(folder)  # fmt: skip
        if not same_policy(folder / "moved", folder / "full"):
            return "lost", "the moved run resumed to another policy than an uninterrupted one"
        return None

    def copied_finished(folder: Path) -> Any:
        import shutil

        shutil.copytree(folder / "run", folder / "copy", ignore=shutil.ignore_patterns(".lock"))
        return resume_memmap(folder, run="copy")

    def td3_on_sac(folder: Path) -> Any:
        return sac_run("algorithm=td3", "resume_allow_changes=true", "algorithm.iterations=3",
                       f"resume={folder / 'run'}", run="td3")(folder)  # fmt: skip

    def memmap_switched(on: bool) -> Callable[[Path], Any]:
        def act(folder: Path) -> Any:
            sac_run(f"algorithm.memmap={not on}", "algorithm.buffer_size=2000",
                    "algorithm.iterations=2")(folder)  # fmt: skip
            return sac_run(f"algorithm.memmap={on}", "algorithm.buffer_size=2000",
                           "algorithm.iterations=3", "resume_allow_changes=true",
                           f"resume={folder / 'run'}")(folder)  # fmt: skip

        return act

    def empty_actions(folder: Path, result: Any) -> tuple[str, str] | None:
        if not (isinstance(result, np.ndarray) and result.shape == (0, 1)):
            return "silent", f"an empty batch gave {result!r}"
        return None

    def exact(folder: Path, result: Any) -> tuple[str, str] | None:
        return None if result is True else ("lost", "the resumed online run ended elsewhere")

    def evaluated(folder: Path, result: Any) -> tuple[str, str] | None:
        return None if (folder / "eval.json").is_file() else ("silent", "no eval.json written")

    out += [
        Case("offpolicy", "the memmap replay dir a file", replay_a_file,
             r"run_dir=.*a file stands where a directory goes.*replay"),
        Case("offpolicy", "memmap killed after its first rows, before checkpoint 1",
             killed_in_its_first_iteration, None, resumes_as_uninterrupted()),
        Case("offpolicy", "a moved memmap run resumed in place", memmap_then(moved), None,
             moved_same),
        Case("offpolicy", "a copy of a finished memmap run resumed", memmap_then(copied_finished, 3),
             None),
        Case("offpolicy", "the replay dir deleted, then resumed",
             memmap_then(lambda f: (__import__("shutil").rmtree(f / "run" / "replay"),
                                    resume_memmap(f))),
             r"replay store .*replay is missing"),
        Case("offpolicy", "16 flipped bits in replay/next/reward.memmap", memmap_then(flip_replay_bits),
             r"next/reward\.memmap: rows .* do not match the checksum"),
        Case("offpolicy", "counters.carry 0.0 -> 2.0 in the checkpoint", memmap_then(set_carry),
             r"checkpoint\.pt: its stored values do not match the checksum"),
        *(Case("offpolicy", f"a flipped bit in the checkpoint's plain data ({k})",
               memmap_then(lambda f, k=k: flip_plain_bit(f, k)),
               r"checkpoint\.pt.*(checksum|not a readable|truncated|not a kernel_rl|code)")
          for k in range(6)),
        Case("offpolicy", "resume_allow_changes=true algorithm=td3 on a SAC checkpoint",
             memmap_then(td3_on_sac), r"is of algorithm=sac, not algorithm=td3"),
        Case("offpolicy", "algorithm.memmap switched on at resume", memmap_switched(True), None),
        Case("offpolicy", "algorithm.memmap switched off at resume", memmap_switched(False), None),
        Case("offpolicy", "predict on an empty batch of a Box policy",
             predict_on_an_empty_box_batch, None, empty_actions),
        Case("offpolicy", "algorithm=online debug=tiny seed=5: 2 + a resume to 4 equal 4",
             online_resumes_exactly, None, exact),
        Case("offpolicy", "evaluate checkpoint=<a Pendulum run> env.name=Pendulum-v1",
             evaluate_by_env_name, None, evaluated),
    ]  # fmt: skip
    return out


def cases(groups: tuple[str, ...] = GROUPS) -> list[Case]:
    make = {"config": config_cases, "env": env_cases, "files": file_cases, "api": api_cases,
            "offpolicy": offpolicy_cases, "multirun": multirun_cases,
            "signals": signal_cases}  # fmt: skip
    return [c for g in groups for c in make[g]()]


def probe(groups: tuple[str, ...] = GROUPS, verbose: bool = False) -> list[dict]:
    """Run every case of ``groups``; one record per case (group, name, outcome, detail)."""
    import logging
    import warnings

    logging.getLogger("torchrl").setLevel(logging.ERROR)
    warnings.filterwarnings("ignore")
    torch.set_num_threads(1)
    records = []
    for case in cases(groups):
        with tempfile.TemporaryDirectory(prefix="probe_") as tmp:
            outcome, detail = classify(case, Path(tmp))
        records.append({"group": case.group, "name": case.name, "outcome": outcome,
                        "detail": detail})  # fmt: skip
        if verbose or outcome != "clean":
            print(f"[{outcome:7}] {case.group:8} {case.name}: {detail}", flush=True)
    return records


def table(records: list[dict]) -> str:
    """Counts per group and outcome, as a markdown table."""
    outcomes = ("clean", "unclear", "late", "silent", "lost")
    counts = Counter((r["group"], r["outcome"]) for r in records)
    groups = [g for g in GROUPS if any(r["group"] == g for r in records)]
    lines = ["| group | cases | " + " | ".join(outcomes) + " |",
             "| --- | --- |" + " --- |" * len(outcomes)]  # fmt: skip
    for g in [*groups, "all"]:
        row = [counts[(g, o)] if g != "all" else sum(counts[(x, o)] for x in groups)
               for o in outcomes]  # fmt: skip
        lines.append(f"| {g} | {sum(row)} | " + " | ".join(map(str, row)) + " |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--groups", default=",".join(GROUPS))
    parser.add_argument("--verbose", action="store_true")
    parser.add_argument("--json", help="write every case's record here")
    args = parser.parse_args()
    started = time.perf_counter()
    records = probe(tuple(args.groups.split(",")), args.verbose)
    print(table(records))
    print(f"{len(records)} cases in {time.perf_counter() - started:.0f} s")
    if args.json:
        Path(args.json).write_text(json.dumps(records, indent=1))
    sys.exit(1 if any(r["outcome"] != "clean" for r in records) else 0)


if __name__ == "__main__":
    main()
