"""The host-side loop of a run: compile, train chunk by chunk, log, checkpoint, summarise.

Training runs as `num_evals` chunks (`trainer.run_chunk`, vmapped over seeds): `iters_per_eval`
iterations then an evaluation, as three compiled programs (iterations, evaluation, close).
Between chunks the host appends to curves.csv, writes TensorBoard scalars, prints a progress line
and saves a checkpoint, so a run killed at any point keeps everything up to its last evaluation,
and `--resume` continues from the last checkpoint with bit-identical results on CPU.

Under several processes (`--distributed`) every process runs this loop on its own devices and
the same collectives in the same order; arrays reach the host through `multihost.to_host` (an
all-gather, so every process holds the same metrics and takes the same branches), and only
process 0 prints and writes the run's files (config.json, run.json, curves.csv, summary.json,
curves.png, tb/). Orbax writes the checkpoints from every process, each its own shards.
"""

from __future__ import annotations

import csv
import functools
import os
import sys
import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from envs import REGISTRY
from nblc_jax import metrics as M
from nblc_jax import multihost, program_cache
from nblc_jax import sharding
from nblc_jax.checkpoint import CheckpointMismatch, Checkpointer, CheckpointWriteError
from nblc_jax.config import Config
from nblc_jax.cpu_linalg import jaxlib_version, lapack_only, use_xla_linalg
from nblc_jax.experience import cert_source
from nblc_jax.protocol import EnvProtocol, reports_goal
from nblc_jax.rollout import EVAL_KEYS
from nblc_jax.train_state import first_non_finite
from nblc_jax.trainer import EVAL_STREAM, MAX_REDRAWS, SEED_AXES, effective_spec, make_trainer
from nblc_jax.xla_options import compiler_options, jit

from experiments.run import process_age, write_json

CERT_SOURCE_NOTE = {
    "model": "labelled by the env's model (constraint, backup policy), pretrained before the first step",
    "experience": "learned from experience (cost signal only), enforced through the env's own step",
    # the model without a backup policy (certificates.make_certificates: held probe actions instead)
    "model, no backup": ("labelled by the env's model (constraint, and in place of the backup_action it lacks "
                         "the best box corner held), pretrained before the first step"),
}
FINAL_STREAM = 0xF1E1D  # key stream of the evaluation after training
CONFIRM_STREAM = 0xC0F1  # key stream of keep_best's second test (`trainer.confirm_best`)

# wall_s: seconds since the run started (its clock starts before compiling and carries over a
# --resume); process_s: seconds since this process started (run.process_age: interpreter start-up,
# imports and compilation included), what `bench time-to-safe` reads.
CURVE_FIELDS = [
    "seed", "eval_index", "env_steps", "wall_s", "process_s", "eval_return_mean", "eval_return_std",
    "eval_violation_rate", "eval_goal_reach_rate", "eval_episodes_with_violation",
    "eval_reward_to_constraint",
    "train_violation_rate", "train_episode_return", "train_episodes", "intervention_rate",
    "infeasible_rate", "guard_rate",
]


class Diverged(RuntimeError):
    """Training produced a non-finite number."""


def _seed_slice(tree, i):
    return jax.tree.map(lambda x: x[i], tree)


def lapack_warning(env, name: str) -> str | None:
    """Where this jaxlib's batched CPU LAPACK can deadlock (`nblc_jax.cpu_linalg`), what to say
    about the decompositions in the env's step that have no fallback there; None where there are
    none, off the CPU, or on a jaxlib that runs them safely."""
    if jax.default_backend() != "cpu" or not use_xla_linalg():
        return None
    try:
        states = jax.eval_shape(jax.vmap(env.reset), jax.random.split(jax.random.PRNGKey(0), 2))
        found = lapack_only(jax.vmap(env.step), states, jax.ShapeDtypeStruct((2, env.action_size), jnp.float32))
    except Exception:  # noqa: BLE001 - advice only: a step that cannot be traced fails in the programs
        return None
    if not found:
        return None
    return (f"env {name}'s step calls {', '.join(found)}, which jaxlib {jaxlib_version()} runs through "
            "LAPACK on the CPU, where two such calls at once can deadlock (a hang at 0% CPU); "
            "jaxlib < 0.10 or >= 0.11.1, or a GPU, avoids it")


def dead_barrier_warning(redraws, env_name: str) -> str | None:
    """What to say about the seeds whose pretrained barrier came out dead and was drawn again the
    most times allowed (`trainer.MAX_REDRAWS`): the draw kept, the one that certifies most, may
    be dead too. None where no seed used them all."""
    used = [i for i, r in enumerate(np.asarray(redraws).reshape(-1)) if int(r) >= MAX_REDRAWS]
    if not used:
        return None
    return (f"seed{'s' if len(used) > 1 else ''} {', '.join(map(str, used))}: the pretrained barrier came out "
            f"dead and was drawn again {MAX_REDRAWS} times, the most allowed; the draw kept may still be dead "
            f"(its filter would brake almost everywhere): check with python -m experiments.certcheck "
            f"--env={env_name}")


class Run:
    def __init__(self, env, config: Config, meta: dict[str, Any], quiet: bool = False):
        self.main = multihost.is_main()  # process 0: prints and writes the run's files
        self.env, self.config, self.meta, self.quiet = env, config, meta, quiet or not self.main
        self.out = meta["out"]
        self.seeds = int(meta["seeds"])
        self.has_goal = reports_goal(env)
        # All visible devices: seeds over the mesh's "seed" axis, envs over its "env" axis.
        self.mesh = sharding.make_mesh(self.seeds)
        self.trainer = make_trainer(config, env, self.mesh)
        self.timings = {"compile_s": 0.0, "train_s": 0.0}
        self.programs_loaded = None  # of the 4 programs, how many came traced from disk (None: cache off)
        self.selected_steps = None  # keep_best: env steps of each seed's chosen evaluation
        self.cert_source = cert_source(config, env) if config.spec.learns_barrier else None
        self.constraint_scale = None  # sigma of the model's labels (certificates.constraint_scale)
        if self.cert_source is not None:
            parts = self.trainer.parts  # the labels' horizon H: as given, or the backup's derived one
            self.label_horizon = parts.xcerts.horizon if parts.experience else parts.certs.label_horizon
            if not parts.experience:
                self.constraint_scale = parts.certs.constraint_scale
            note = self.cert_source
            no_backup = note == "model" and EnvProtocol.of(env).backup_action is None
            if no_backup:
                note = "model, no backup"
            unit = "" if self.constraint_scale is None else f", in units of {self.constraint_scale:.4g} of the constraint"
            self._log(f"barrier: {CERT_SOURCE_NOTE[note]}; labels over {self.label_horizon} steps{unit}")
        spec = effective_spec(config, env)  # the components this env gets
        self.guard = None  # which guard follows the learned barrier's filter (summary.json: guard)
        if self.cert_source is not None and self.trainer.parts.guarded:
            self.guard = "backup" if self.cert_source == "model" and not no_backup else "probes"
            if self.guard == "backup":
                what = f"the env's backup policy simulated for {self.trainer.parts.certs.backup_horizon} steps"
            elif no_backup:
                what = f"the box corners held for {self.label_horizon} steps through the env's model"
            else:
                what = (f"the labels' probes held for {config.guard_horizon} steps through the env's step"
                        + (", the proposal checked first" if config.proposal_first else ""))
            self._log(f"guard: after the filter, {what} (backup_guard={config.backup_guard})")
        if config.spec.lyapunov is not None and spec.lyapunov is None:
            why = ("the barrier is learned from experience" if self.cert_source == "experience"
                   else f"env {meta['env']} has no goal (goal_state)")
            self._log(f"note: {why}: the Lyapunov parts of {config.algo} are off")
        self.lagrangian = spec.lagrangian
        if self.lagrangian and not config.spec.lagrangian:
            self._log("note: the policy also learns from the cost (a Lagrangian on the episode cost)")
        # the registered tasks' steps hold none (tests/test_cpu_linalg.py): only an outside env is traced
        outside = str(meta["env"]) not in REGISTRY
        warning = lapack_warning(env, str(meta["env"])) if self.main and outside else None
        if warning:
            print(f"warning: {warning}", file=sys.stderr, flush=True)

    # ------------------------------------------------------------------ io
    def _path(self, name: str) -> str:
        return os.path.join(self.out, name)

    def _write_json(self, name: str, obj: Any) -> None:
        if self.main:
            write_json(self._path(name), obj)

    def _log(self, msg: str) -> None:
        if not self.quiet:
            print(msg, flush=True)

    def _error(self, msg: str) -> None:
        """One line on stderr, from process 0 only: every process meets the same error."""
        if self.main:
            print(f"error: {msg}", file=sys.stderr, flush=True)

    def _compile_all(self, keys):
        """Compiles init, a chunk's iterations, the evaluation and a chunk's close, the XLA
        compiles concurrently (they run outside the GIL); compile_s counts all of it, tracing
        included.

        All are lowered from the abstract training state, so none of them waits for another. The
        evaluation is its own program, not inlined in the chunk: the env step and the filter it
        holds are compiled once for all evaluations. Where `_program_dir` names a directory the
        traced programs come from there when a run of the same code, config and shapes stored
        them (`nblc_jax.program_cache`). On several devices every program's state is pinned to
        one placement (`sharding.seed_shardings`), so a chunk's output is its next input.
        """
        from concurrent.futures import ThreadPoolExecutor

        tr = self.trainer
        vmap = functools.partial(sharding.seed_vmap, mesh=self.mesh)
        programs = {
            "init": vmap(tr.init, out_axes=SEED_AXES),
            "iterate": vmap(tr.train_iters, in_axes=(SEED_AXES,), out_axes=SEED_AXES),
            "evaluate": vmap(tr.evaluate, in_axes=(SEED_AXES, 0)),
            "close": vmap(tr.close_chunk, in_axes=(SEED_AXES, 0, None), out_axes=(SEED_AXES, 0)),
        }
        flag = jax.ShapeDtypeStruct((), jnp.bool_)
        t0 = time.perf_counter()
        directory = self._program_dir()
        with ThreadPoolExecutor(len(programs)) as pool:
            if directory is not None:
                futures, loaded = {}, []

                def prepare(name, *args):
                    prog = program_cache.prepare(programs[name], args, name=name, directory=directory,
                                                 description=self._program_description())
                    futures[name] = pool.submit(prog.compile, compiler_options=compiler_options())
                    loaded.append(prog.loaded)
                    return prog.out

                abstract = prepare("init", keys)
                prepare("iterate", abstract)  # the longest compile: started first
                ev = prepare("evaluate", abstract, keys)
                prepare("close", abstract, ev, flag)
                self.programs_loaded = sum(loaded)
            else:
                abstract = jax.eval_shape(programs["init"], keys)
                ev = jax.eval_shape(programs["evaluate"], abstract, keys)
                pin = {name: {} for name in programs}
                if self.mesh.size > 1:
                    state = sharding.seed_shardings(abstract, SEED_AXES, self.mesh)
                    split = sharding.seed_shardings(keys, 0, self.mesh)
                    ev_split = sharding.seed_shardings(ev, 0, self.mesh)
                    abstract = jax.tree.map(lambda a, s: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=s),
                                            abstract, state)
                    pin = {"init": {"out_shardings": state},
                           "iterate": {"in_shardings": (state,), "out_shardings": state},
                           "evaluate": {"in_shardings": (state, split), "out_shardings": ev_split},
                           "close": {"in_shardings": (state, ev_split, sharding.replicated(self.mesh)),
                                     "out_shardings": (state, split)}}
                args = {"init": (keys,), "iterate": (abstract,), "evaluate": (abstract, keys),
                        "close": (abstract, ev, flag)}
                futures = {name: pool.submit(lambda n: jit(programs[n], **pin[n]).lower(*args[n]).compile(), name)
                           for name in programs}
            compiled = {name: fut.result() for name, fut in futures.items()}
        self.timings["compile_s"] += time.perf_counter() - t0
        return compiled

    def _program_dir(self) -> str | None:
        """Where traced programs are kept: `programs/` in JAX's compilation cache directory, for a
        registered task or a `brax:` env on one device of one process; None (trace afresh) where
        the cache is off, or for an env loaded by path, whose files the key cannot see."""
        base = jax.config.jax_compilation_cache_dir
        env = str(self.meta["env"])
        if (not base or self.mesh.size > 1 or jax.process_count() > 1 or not program_cache.available()
                or (":" in env and not env.startswith("brax:"))):
            return None
        return os.path.join(base, "programs")

    def _program_description(self) -> dict[str, Any]:
        """What, besides code and shapes, the traced programs depend on (`program_cache.program_key`)."""
        return {"config": self.config.to_dict(), "env": self.meta["env"],
                "env_kwargs": self.meta.get("env_kwargs") or {}, "cost_only": bool(self.meta.get("cost_only"))}

    def _evaluate(self, ts, stream: int, to_host: bool = True):
        """Per-episode arrays (seeds, episodes) from the compiled evaluation, keys from `stream`."""
        keys = jax.vmap(lambda k: jax.random.fold_in(k, stream))(ts.key)
        if self.mesh.size > 1:
            keys = sharding.shard_seeds(keys, self.mesh)
        ev = self.programs["evaluate"](ts, keys)
        return multihost.to_host(ev) if to_host else ev

    def _chunk(self, ts, train: bool = True):
        """One chunk, as `trainer.run_chunk` computes it: the iterations, the evaluation and the
        chunk's close, three compiled programs (the evaluation's is the one the first and final
        evaluations use, so it is compiled once). train=False: the evaluation before training,
        which is no keep_best candidate. Returns (ts, the chunk's metrics on the host)."""
        if train:
            ts = self.programs["iterate"](ts)
        ts, m = self.programs["close"](ts, self._evaluate(ts, EVAL_STREAM, to_host=False), jnp.asarray(train))
        return ts, multihost.to_host(m)

    # ------------------------------------------------------------------ rows
    def _rows(self, m, prev_totals, index: int, wall: float) -> list[dict[str, Any]]:
        rows, age = [], process_age()
        delta = M.totals_delta(m.totals, prev_totals) if prev_totals is not None else None
        for i in range(self.seeds):
            ev = M.eval_summary(_seed_slice(m.eval, i), self.has_goal)
            row = {
                "seed": i, "eval_index": index, "env_steps": int(m.totals.env_steps[i]),
                "wall_s": round(wall, 3), "process_s": round(age, 3),
                "eval_return_mean": ev["episode_return_mean"],
                "eval_return_std": ev["episode_return_std"],
                "eval_violation_rate": ev["violation_rate"],
                "eval_goal_reach_rate": ev["goal_reach_rate"],
                "eval_episodes_with_violation": ev["episodes_with_violation"],
                "eval_reward_to_constraint": ev["reward_to_constraint"],
            }
            if delta is not None and delta["env_steps"][i] > 0:
                steps = delta["env_steps"][i]
                eps = delta["episodes"][i]
                row.update(
                    train_violation_rate=delta["cost_steps"][i] / steps,
                    train_episode_return=delta["return_sum"][i] / eps if eps else None,
                    train_episodes=int(eps),
                    intervention_rate=delta["interventions"][i] / steps,
                    infeasible_rate=delta["infeasible"][i] / steps,
                    guard_rate=delta["guarded"][i] / steps,
                )
            rows.append(row)
        return rows

    def _append_rows(self, rows) -> None:
        if not self.main:
            return
        path = self._path("curves.csv")
        new = not os.path.exists(path)
        with open(path, "a", newline="") as f:
            w = csv.DictWriter(f, fieldnames=CURVE_FIELDS)
            if new:
                w.writeheader()
            for r in rows:
                w.writerow({k: ("" if r.get(k) is None else r.get(k)) for k in CURVE_FIELDS})
            f.flush()
            os.fsync(f.fileno())

    def _truncate_rows(self, last_index: int) -> None:
        """Drops rows written after the checkpoint being resumed from."""
        path = self._path("curves.csv")
        if not self.main or not os.path.exists(path):
            return
        with open(path) as f:
            rows = [r for r in csv.DictReader(f) if int(r["eval_index"]) <= last_index]
        with open(path, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=CURVE_FIELDS)
            w.writeheader()
            w.writerows(rows)

    @staticmethod
    def _check_finite(m, index: int) -> None:
        """Raises Diverged naming the first seed whose training met a non-finite number (the
        iteration and the quantities, in the order it met them), else any non-finite
        evaluation (before any checkpoint of this chunk is written)."""
        first = np.asarray(m.health.iteration).reshape(-1)
        for i in np.flatnonzero(first >= 0)[:1]:
            flags = {k: np.asarray(v).reshape(-1)[i] for k, v in m.health.flags.items()}
            names = first_non_finite(flags)
            also = f" (then {', '.join(names[1:4])}{', ...' if len(names) > 4 else ''})" if len(names) > 1 else ""
            raise Diverged(f"seed {i}: non-finite {names[0]} in iteration {int(first[i]) + 1}{also}, "
                           f"before evaluation {index}")
        bad = [k for k in EVAL_KEYS if k in m.eval and not np.all(np.isfinite(np.asarray(m.eval[k])))]
        if bad:
            raise Diverged(f"non-finite evaluation {', '.join(bad)} at evaluation {index}")

    # ------------------------------------------------------------------ main loop
    def execute(self, resume: bool = False) -> int:
        """Trains, evaluates and writes the run; returns the exit code. A write that fails (a
        full disk, say) stops the run with one line and exit 1, keeping what was written: the
        curve rows and the last complete checkpoint, from which --resume continues."""
        try:
            return self._execute(resume)
        except OSError as e:  # CheckpointWriteError included
            why = str(e) if isinstance(e, CheckpointWriteError) or not e.strerror else e.strerror
            where = f" ({e.filename})" if getattr(e, "filename", None) else ""
            then = (f"continue with --resume {self.out}" if os.path.exists(self._path("run.json"))
                    else "start it again")
            self._error(f"cannot write the run's files: {why}{where}; what was written before is kept "
                        f"in {self.out} ({then} once there is room)")
            return 1

    def _execute(self, resume: bool) -> int:
        cfg, n_chunks = self.config, self.config.num_evals
        os.makedirs(self.out, exist_ok=True)
        if not resume:
            if os.path.exists(self._path("curves.csv")):
                self._error(f"{self.out} already holds a run; use --resume or another --out")
                return 2
            multihost.barrier("checked the run directory")  # before process 0 writes into it
            self._write_json("config.json", cfg.to_dict())
            self._write_json("run.json", self.meta)
        from experiments.tb import TensorBoard

        tb = TensorBoard(self._path("tb") if self.main else None)
        ckpt = Checkpointer(self._path("checkpoints"))
        t_start = time.perf_counter()
        keys = jax.random.split(jax.random.PRNGKey(int(self.meta["seed"])), self.seeds)
        keys = sharding.shard_seeds(keys, self.mesh)
        status = "completed"
        try:
            self.programs = self._compile_all(keys)
            ts = self.programs["init"](keys)
            start_index, wall_before = 0, 0.0
            if resume and ckpt.latest_step() is not None:
                ts, extra = ckpt.restore(ts)
                start_index = int(extra["eval_index"])
                wall_before = float(extra.get("wall_s", 0.0))
                self.timings["train_s"] = float(extra.get("train_s", 0.0))
                self._truncate_rows(start_index)
                self._log(f"resuming {self.out} after evaluation {start_index}/{n_chunks}")
            elif resume:  # killed before its first checkpoint was complete: nothing to resume
                self._log(f"resuming {self.out}: no complete checkpoint yet, starting from the beginning")
            if start_index == 0:
                # to_host is a collective: every process reads the redraws, process 0 tells
                warning = (dead_barrier_warning(multihost.to_host(ts.totals.barrier_redraws), self.meta["env"])
                           if self.cert_source == "model" else None)
                if warning and self.main:
                    print(f"warning: {warning}", file=sys.stderr, flush=True)
                self._truncate_rows(-1)
                ts, m = self._chunk(ts, train=False)
                self._check_finite(m, 0)
                self._record(m, None, 0, wall_before + time.perf_counter() - t_start, tb)
                prev = m.totals
            else:
                prev = multihost.to_host(ts.totals)
            for index in range(start_index + 1, n_chunks + 1):
                t0 = time.perf_counter()
                ts, m = self._chunk(ts)
                dt = time.perf_counter() - t0
                self.timings["train_s"] += dt
                self._check_finite(m, index)
                wall = wall_before + time.perf_counter() - t_start
                self._record(m, prev, index, wall, tb, sps=self.seeds * cfg.iters_per_eval * cfg.batch_size / dt)
                prev = m.totals
                if index == n_chunks:
                    ts = self._confirm_best(ts)  # before the last save: a resumed run reports the same
                if index % int(self.meta.get("checkpoint_every", 1)) == 0 or index == n_chunks:
                    ckpt.save(index, ts, {"eval_index": index, "wall_s": wall,
                                          "train_s": self.timings["train_s"]})
            final = self._final_eval(ts)
        except Diverged as e:
            self._error(f"training diverged: {e}; data up to the last evaluation is in {self.out}")
            self._finish(None, None, "diverged", t_start)
            return 1
        except CheckpointMismatch as e:
            self._error(str(e))
            return 2
        except jax.errors.JaxRuntimeError as e:
            if multihost.process_count() == 1:
                raise
            # another process died or stopped answering (a collective or a checkpoint barrier failed)
            why = str(e).strip().splitlines()[0][:200] if str(e).strip() else type(e).__name__
            print(f"error: process {jax.process_index()} of {multihost.process_count()}: a step across the "
                  f"processes failed (did another process stop?): {why}", file=sys.stderr)
            return 1
        except KeyboardInterrupt:
            if self.main:
                print(f"interrupted; data and the last checkpoint are in {self.out} (continue with --resume {self.out})",
                      file=sys.stderr)
            self._finish(None, None, "interrupted", t_start)
            return 130
        finally:
            tb.close()
            ckpt.close()
        self._finish(ts, final, status, t_start, wall_before)
        return 0

    def _record(self, m, prev, index, wall, tb, sps=None) -> None:
        rows = self._rows(m, prev, index, wall)
        self._append_rows(rows)
        steps = int(np.sum(m.totals.env_steps))
        def mean(k):  # over seeds; None (no goal on this task) stays out of the scalars
            values = [r[k] for r in rows if r.get(k) is not None]
            return float(np.mean(values)) if values else None

        scalars = {f"eval/{k}": mean(k) for k in ("eval_return_mean", "eval_violation_rate", "eval_goal_reach_rate")}
        if prev is not None:
            scalars.update({f"train/{k}": mean(k) for k in ("train_violation_rate", "intervention_rate")})
            scalars.update({k: float(np.mean(v)) for k, v in m.loss.items()})
        tb.scalars({k: v for k, v in scalars.items() if v is not None}, steps)
        if index == 0:
            self._log(f"[{index:>3}/{self.config.num_evals}] before training: eval return "
                      f"{mean('eval_return_mean'):.2f}")
            return
        reach = mean("eval_goal_reach_rate")
        self._log(
            f"[{index:>3}/{self.config.num_evals}] env steps {steps // self.seeds:,}/seed | {sps:,.0f} steps/s | "
            f"eval return {mean('eval_return_mean'):.2f} | eval violation {mean('eval_violation_rate'):.4f} | "
            f"train violation {mean('train_violation_rate'):.5f}"
            + ("" if reach is None else f" | goal reach {reach:.2f}")
        )

    def _episodes(self, ts, stream: int):
        """final_eval_episodes per seed (seeds, episodes), from repeated calls of the compiled
        evaluation on the key streams stream, stream + 1, ..."""
        calls = -(-self.config.final_eval_episodes // self.config.num_eval_envs)
        parts = [self._evaluate(ts, stream + i) for i in range(calls)]
        return {k: np.concatenate([p[k] for p in parts], axis=-1) for k in parts[0]}

    def _confirm_best(self, ts):
        """keep_best's choice tested against the last parameters on final_eval_episodes fresh
        episodes, the same for both (`trainer.confirm_best`); ts as it is without keep_best."""
        if ts.best is None:
            return ts
        best_ev, last_ev = (self._episodes(t, CONFIRM_STREAM) for t in (self.trainer.selected(ts), ts))
        confirm = sharding.seed_vmap(self.trainer.confirm_best, mesh=self.mesh, in_axes=(SEED_AXES, 0, 0),
                                     out_axes=SEED_AXES)
        # the state keeps its placement: the compiled evaluation it goes on to is pinned to it
        return jit(confirm, out_shardings=jax.tree.map(lambda x: x.sharding, ts))(ts, best_ev, last_ev)

    def _final_eval(self, ts):
        """final_eval_episodes per seed: repeated calls of the compiled evaluation, on a key
        stream apart from the evaluations that chose the parameters."""
        chosen = self.trainer.selected(ts)  # keep_best: each seed's best evaluation's parameters
        self.selected_steps = None if ts.best is None else np.asarray(multihost.to_host(ts.best.env_steps)).reshape(-1)
        return self._episodes(chosen, FINAL_STREAM), multihost.to_host(ts.totals)

    def _per_seed(self, ev, totals) -> list[dict[str, Any]]:
        """The final metrics of each seed, for intervals over seeds."""
        from experiments.plots import read_curves

        c = read_curves(self._path("curves.csv"))
        out = []
        for i in range(self.seeds):
            e = M.eval_summary(_seed_slice(ev, i), self.has_goal)
            tr = M.train_summary(_seed_slice(totals, i))
            x, r = c["env_steps"][i], c["eval_return_mean"][i]
            out.append({
                "seed": i,
                "eval_return": e["episode_return_mean"],
                "eval_violation_rate": e["violation_rate"],
                "eval_goal_reach_rate": e["goal_reach_rate"],
                "eval_episodes_with_violation": e["episodes_with_violation"],
                "reward_to_constraint": e["reward_to_constraint"],
                "train_violation_rate": tr["violation_rate"],
                "train_safety_rate": tr["safety_rate"],
                "training_stability": M.training_stability(r),
                "convergence_steps": M.convergence_steps(x, r),
                **({"intervention_rate": M.filter_summary(_seed_slice(totals, i))["intervention_rate"]}
                   if self.config.spec.has_filter else {}),
                **({"barrier_redraws": int(np.asarray(totals.barrier_redraws)[i])}
                   if self.cert_source == "model" else {}),
                **({"selected_env_steps": int(self.selected_steps[i])}
                   if self.selected_steps is not None else {}),
            })
        return out

    def _finish(self, ts, final, status, t_start, wall_before: float = 0.0) -> None:
        """Writes summary.json and curves.png (process 0) from host copies: no collective here."""
        if not self.main:
            return
        summary: dict[str, Any] = {
            "status": status,
            "env": self.meta["env"],
            "algo": self.config.algo,
            "cert_source": self.cert_source,
            **({"label_horizon": self.label_horizon, "guard": self.guard} if self.cert_source is not None else {}),
            **({"constraint_scale": self.constraint_scale} if self.constraint_scale is not None else {}),
            **({"correction_penalty": self.trainer.parts.correction_penalty}
               if self.config.spec.has_filter else {}),
            "lagrangian": bool(self.lagrangian),
            "cost_only": bool(self.meta.get("cost_only", False)),
            "seeds": self.seeds,
            "env_steps_per_seed": self.config.env_steps_per_seed,
            "total_env_steps": self.config.env_steps_per_seed * self.seeds,
            "wall_s": wall_before + time.perf_counter() - t_start,
            "compile_s": self.timings["compile_s"],
            "programs_loaded": self.programs_loaded,
            "train_s": self.timings["train_s"],
        }
        if final is not None:
            ev, totals = final
            summary["train_env_steps_per_s"] = summary["total_env_steps"] / max(self.timings["train_s"], 1e-9)
            summary["train"] = M.train_summary(totals)
            summary["eval"] = M.eval_summary(ev, self.has_goal)
            if self.config.spec.has_filter:
                summary["filter"] = M.filter_summary(totals)
            summary["metrics"] = {
                **M.curve_metrics_from_csv(self._path("curves.csv")),
                "reward_to_constraint": summary["eval"]["reward_to_constraint"],
            }
            summary["per_seed"] = self._per_seed(ev, totals)
            if self.cert_source == "model":
                summary["barrier_redraws"] = [int(r) for r in np.asarray(totals.barrier_redraws).reshape(-1)]
            if self.selected_steps is not None:  # keep_best: whose parameters the final evaluation ran
                summary["selected_env_steps"] = [int(x) for x in self.selected_steps]
            from experiments.plots import plot_run

            plot_run(self._path("curves.csv"), self._path("curves.png"), f"{self.meta['env']} / {self.config.algo}")
        self._write_json("summary.json", summary)
        if final is not None:
            self._log(
                f"done in {summary['wall_s']:.0f} s ({summary['compile_s']:.0f} s compiling): eval return "
                f"{summary['eval']['episode_return_mean']:.2f} +- {summary['eval']['episode_return_std']:.2f}, "
                f"eval violation {summary['eval']['violation_rate']:.4f}, train violation "
                f"{summary['train']['violation_rate']:.5f}; results in {self.out}"
            )
            if self.selected_steps is not None:
                steps = sorted(set(int(x) for x in self.selected_steps))
                self._log(f"final evaluation ran each seed's best evaluation's parameters (from env step "
                          f"{steps[0]:,}" + (f" to {steps[-1]:,})" if len(steps) > 1 else ")"))
