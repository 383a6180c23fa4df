"""Adversarial states for the learned filters: a derandomized property-based search.

Two filter paths, each compiled once (one jitted function over a fixed-size batch):

  * model: the `nblc` action filter on the unicycle as the trainer builds it
    (`make_certificates` + `make_action_filter`: the CLF-CBF projection with the env's braking
    backup, its soft Lyapunov term on for half the states and off for the others), and the same
    filter with `filter_mode="reject"`;
  * step: the experience-labelled filter of `nblc` on `envs.cost_only(envs.make("unicycle"))`
    (`make_step_filter`: `step_project` through `env.step`, armed, `lost_passes` as by default).

Hypothesis draws the recipe of each batch (seed, speed and proposal scales, how far and where
weights blow up, the shift of the barrier's output), derandomized so that a failure reproduces;
NumPy draws the batch. Every recipe runs five barriers, edited from freshly drawn params:
"shifted" (output bias moved, so that the level set crosses the domain), "flat_zero" (all weights
zero, h = 0: zero gradient on the boundary), "flat_negative" (zero gradient, h < 0: no action is
ever certified), "exploding" (kernels x 1e3-1e6) and "negative" (h << 0, varying: an infeasible
box almost everywhere). The states of a batch: uniform on the domain, at and near hazard centres,
at 10-1000x the domain's speed, far outside the arena at huge headings, at the goal (grad V = 0),
and at a hazard centre at extreme speed; two thirds of them are moved onto the barrier's zero
level by bisection towards a state of the other sign. Proposals: inside the box, on its corners,
and up to 1e6 outside it.

Properties: every action finite and inside [-1, 1]^m, every info value finite, `feasible` in
{0, 1}; a case is infeasible exactly when no action of the box certifies (up to rounding), and
then returns the documented fallback (the env's backup for the action filter; for the step
filter the proposal where h(x) <= 0, else the candidate of largest c); the infeasible cases are
counted, and each search asserts it met them (every case under the flat negative barrier). A
feasible case's action meets the barrier condition as the filter defines it, up to the
condition's rounding (its terms' size, and on the model path the gap between the Lie derivative
by reverse and by forward mode, which is large only where blown-up weights saturate h). Each path asserts
>= 10,000 drawn states, the level set reached and the gradient exploded.

A case the search found is kept as its own test: the closed-form soft projection once returned an
action one float32 ulp outside the box (`test_the_soft_projection_stays_inside_the_box`).
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import tiny_config
from hypothesis import Phase, given, settings
from hypothesis import strategies as st

import envs
from envs import unicycle
from envs.unicycle import SENSED
from nblc_jax.certificates import BarrierNet, make_certificates
from nblc_jax.experience import make_experience_certificates
from nblc_jax.filter import INFO_KEYS, box_probes
from nblc_jax.projection import project_soft
from nblc_jax.safety_layer import make_action_filter, make_step_filter
from nblc_jax.xla_options import jit as project_jit
from nblc_jax.param_keys import BARRIER

BATCH = 1024  # states per call: fixed, so that nothing recompiles
MIN_STATES = 10_000  # per filter path
# Local settings, not a loaded profile: loading one would change the other test files' settings
# in the same worker. derandomize: the same examples on every run, so a failure reproduces; no
# shrinking (each step would run five more batches): the failing recipe and state are printed.
SEARCH = settings(max_examples=2, deadline=None, derandomize=True, database=None,
                  phases=(Phase.explicit, Phase.generate))
BARRIERS = ("shifted", "flat_zero", "flat_negative", "exploding", "negative")
STATE_FAMILIES = ("domain", "hazard_centre", "extreme_speed", "far_away", "at_goal", "centre_fast")
BISECTIONS = 40
V_MAX = unicycle.ACCEL_MAX / unicycle.DRAG  # the unicycle's top speed
ARENA = unicycle.ARENA
CENTRES = np.asarray(unicycle.HAZARD_CENTRES, np.float32)
REL_TOL, ABS_TOL = 1e-4, 1e-6  # of a condition, relative to the size of its terms
EPS32 = float(np.finfo(np.float32).eps)
NOISE_K = 100.0  # see `tolerance`

RECIPES = st.fixed_dictionaries({
    "seed": st.integers(0, 2**31 - 1),
    "speed_exp": st.floats(1.0, 3.0),  # extreme speeds: 10^speed_exp x the domain's
    "proposal_exp": st.floats(0.0, 6.0),  # proposals up to 10^proposal_exp outside the box
    "blow_exp": st.floats(3.0, 6.0),  # exploding kernels: x 10^blow_exp
    "blow_layers": st.sampled_from(("first", "last", "all")),
    "shift": st.floats(-0.5, 0.5),  # output bias of the shifted barrier
    "negative_level": st.floats(1e-6, 100.0),  # the flat negative barrier is h = -this
})


class Tally:
    """Counts over a whole search, asserted after it, so that it cannot pass vacuously."""

    def __init__(self):
        self.states = 0
        self.infeasible = dict.fromkeys(BARRIERS, 0)
        self.fallbacks = 0  # infeasible cases whose fallback was checked
        self.on_boundary = 0  # bisected states with |h| < 1e-4 (shifted barrier)
        self.max_grad = 0.0  # largest |grad h| under the exploding barrier

    def count(self, barrier, s, snap, h, grad_norm, infeasible, fallbacks):
        self.states += s.shape[0]
        self.infeasible[barrier] += int(np.sum(infeasible))
        self.fallbacks += int(fallbacks)
        if barrier == "shifted":
            self.on_boundary += int(np.sum((np.asarray(snap) > 0) & (np.abs(h) < 1e-4)))
        if barrier == "exploding":
            self.max_grad = max(self.max_grad, float(np.max(grad_norm)))

    def check(self):
        assert self.states >= MIN_STATES, self.states
        assert self.infeasible["flat_negative"] == self.states // len(BARRIERS)  # all of them
        assert self.infeasible["negative"] > 0 and self.fallbacks > 0
        assert self.on_boundary > 200, self.on_boundary  # the bisection did reach the level set
        assert self.max_grad > 1e3, self.max_grad  # the blown-up weights did explode the gradient


def tolerance(scale, h, *h_filter):
    """Rounding allowance of a condition recomputed beside the filter: relative to the size of its
    terms, plus NOISE_K times how far the filter's own h(s) is from ours (the same function,
    compiled apart: under blown-up weights rounding alone moves h, and c with it)."""
    noise = sum(np.abs(np.asarray(v) - h) for v in h_filter)
    return REL_TOL * scale + ABS_TOL + NOISE_K * noise


# ---------------------------------------------------------------------------- batches
def draw_batch(seed: int, recipe: dict):
    """States (B, 4), snap flags, proposals (B, 2), goal positions (B, 2) and Lyapunov switches
    (B,) of one batch; every family (STATE_FAMILIES) meets every snap, proposal kind and switch."""
    rng = np.random.default_rng(seed)
    B, i = BATCH, np.arange(BATCH)
    fam = i % len(STATE_FAMILIES)
    snap = (i // len(STATE_FAMILIES)) % 3
    kind = (i // (3 * len(STATE_FAMILIES))) % 4
    lyap = ((i // (12 * len(STATE_FAMILIES))) % 2).astype(np.float32)

    s = np.stack([rng.uniform(-ARENA, ARENA, B), rng.uniform(-ARENA, ARENA, B),
                  rng.uniform(-np.pi, np.pi, B), rng.uniform(-V_MAX, V_MAX, B)], -1)
    centre = CENTRES[rng.integers(0, len(CENTRES), B)]
    # deep inside: exactly at the centre for a quarter, else 1e-7 .. 0.25 m from it
    radius = np.where(rng.random(B) < 0.25, 0.0, 0.5 * 10.0 ** rng.uniform(-7, -0.3, B))
    angle = rng.uniform(-np.pi, np.pi, B)
    near = centre + radius[:, None] * np.stack([np.cos(angle), np.sin(angle)], -1)
    fast = rng.choice([-1.0, 1.0], B) * V_MAX * 10.0 ** recipe["speed_exp"] * rng.uniform(0.5, 1.0, B)
    far = rng.choice([-1.0, 1.0], (B, 2)) * ARENA * rng.uniform(1.0, 300.0, (B, 2))
    s[fam == 1, :2] = near[fam == 1]
    s[fam == 2, 3] = fast[fam == 2]
    s[fam == 3, :2] = far[fam == 3]
    s[fam == 3, 2] = rng.uniform(-1e3, 1e3, B)[fam == 3]
    s[(fam == 4) & (rng.random(B) < 0.5), 3] = 0.0  # at the goal, at rest for half
    s[fam == 5, :2] = centre[fam == 5]
    s[fam == 5, 3] = fast[fam == 5]

    goal = rng.uniform(-3.0, 3.0, (B, 2))
    goal[fam == 4] = s[fam == 4, :2]
    u = rng.uniform(-1.0, 1.0, (B, 2))
    scale = np.select([kind == 2, kind == 3], [10.0 ** recipe["proposal_exp"], 1e6], 1.0)[:, None]
    a_nom = np.where((kind == 1)[:, None], np.sign(u), u * scale)
    f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    return f32(s), jnp.asarray(snap), f32(a_nom), f32(goal), f32(lyap)


def partners(h_values):
    """For each state, the index of a state of the batch where h has the other sign (itself if
    there is none): negatives pair with the most positive states, positives with the most
    negative, cycling through them."""
    order = jnp.argsort(h_values)
    n_neg = jnp.sum(h_values <= 0)
    i = jnp.arange(h_values.shape[0])
    to_neg = order[i % jnp.maximum(n_neg, 1)]
    to_pos = order[h_values.shape[0] - 1 - i % jnp.maximum(h_values.shape[0] - n_neg, 1)]
    return jnp.where(h_values > 0, to_neg, to_pos)


def bisect(h, s_a, s_b, snap):
    """s_a, or (snap 1 / 2) the safe / unsafe end of a bisection of [s_a, s_b] to h's zero level
    where h changes sign on it."""
    ha, hb = h(s_a), h(s_b)
    pos, neg = jnp.where(ha > 0, s_a, s_b), jnp.where(ha > 0, s_b, s_a)

    def body(_, ends):
        pos, neg = ends
        mid = 0.5 * (pos + neg)
        up = h(mid) > 0
        return jnp.where(up, mid, pos), jnp.where(up, neg, mid)

    pos, neg = jax.lax.fori_loop(0, BISECTIONS, body, (pos, neg))
    crosses = (ha > 0) != (hb > 0)
    return jnp.where(crosses & (snap == 1), pos, jnp.where(crosses & (snap == 2), neg, s_a))


def initial_params(shapes, seed: int):
    """Params of the networks' shapes (`jax.eval_shape` of their init) drawn as that init draws
    them (LeCun-normal kernels, zero biases), in NumPy: flax's init would compile, 2 s a path."""
    rng = np.random.default_rng(seed)

    def draw(leaf):
        if len(leaf.shape) < 2:
            return jnp.zeros(leaf.shape, leaf.dtype)
        w = np.clip(rng.standard_normal(leaf.shape), -2.0, 2.0) / np.sqrt(leaf.shape[0])
        return jnp.asarray(w, leaf.dtype)

    return jax.tree.map(draw, shapes)


def barrier_variants(bparams, recipe, offset):
    """The five barriers of a recipe (BARRIERS), edited from a barrier's params pytree.

    offset: the output bias that makes the flat (all-weights-zero) barrier h = 0."""
    layers = bparams["params"]["MLP_0"]
    first, last = sorted(layers)[0], sorted(layers)[-1]
    blown = {"first": {first}, "last": {last}, "all": set(layers)}[recipe["blow_layers"]]

    def build(edit):
        new = {k: edit(k, dict(v)) for k, v in layers.items()}
        return {**bparams, "params": {**bparams["params"], "MLP_0": new}}

    def flat(level):
        def edit(k, v):
            v = {"kernel": jnp.zeros_like(v["kernel"]), "bias": jnp.zeros_like(v["bias"])}
            if k == last:
                v["bias"] = v["bias"] + offset + level
            return v
        return build(edit)

    def shifted(k, v):
        return {**v, "bias": v["bias"] + recipe["shift"]} if k == last else v

    def exploding(k, v):
        return {**v, "kernel": v["kernel"] * 10.0 ** recipe["blow_exp"]} if k in blown else v

    def negative(k, v):
        return {"kernel": 10.0 * v["kernel"], "bias": v["bias"] - 50.0} if k == last else v

    return {
        "shifted": build(shifted), "flat_zero": flat(0.0), "flat_negative": flat(-recipe["negative_level"]),
        "exploding": build(exploding), "negative": build(negative),
    }


def reproducer(what, recipe, barrier, i, **arrays):
    parts = ", ".join(f"{k}={np.asarray(v)[i].tolist()}" for k, v in arrays.items())
    return f"{what}: recipe={recipe}, barrier={barrier!r}, index {i}: {parts}"


def check_finite_and_boxed(a, info, recipe, barrier, s, a_nom):
    """Asserts finite actions and info, |a_i| <= 1 and `feasible` in {0, 1}, per state."""
    a = np.asarray(a)
    bad = ~np.all(np.isfinite(a), -1)
    assert not bad.any(), reproducer("NaN action", recipe, barrier, int(np.argmax(bad)), s=s, a_nom=a_nom, a=a)
    out = ~np.all((a >= -1.0) & (a <= 1.0), -1)
    assert not out.any(), reproducer("action outside the box", recipe, barrier, int(np.argmax(out)),
                                     s=s, a_nom=a_nom, a=a)
    assert set(info) == set(INFO_KEYS)
    for k, v in info.items():
        bad = ~np.isfinite(np.asarray(v))
        assert not bad.any(), reproducer(f"non-finite info[{k!r}]", recipe, barrier, int(np.argmax(bad)),
                                         s=s, a_nom=a_nom, **{k: v})
    assert np.all(np.isin(np.asarray(info["feasible"]), (0.0, 1.0))), (recipe, barrier)


# ---------------------------------------------------------------------------- model path
@functools.lru_cache(maxsize=None)
def model_path():
    """The nblc action filter on the unicycle in both modes, over a batch, with the barrier
    condition c(a) = grad h(s) . f(s, a) + alpha h(s) - margin recomputed beside it."""
    env = envs.make("unicycle")
    # the projection's own properties: without the backup guard, which may replace its pick
    cfg = tiny_config(algo="nblc", backup_guard="off")
    certs = make_certificates(env, cfg)
    project = make_action_filter(cfg, env, certs)
    reject = make_action_filter(cfg.replace(filter_mode="reject"), env, certs)
    low, high = -jnp.ones(2), jnp.ones(2)
    corners = box_probes(low, high)[:-1]

    def one(params, s_a, s_b, snap, a_nom, goal, lyap_on):
        h = certs.barrier(params[BARRIER])
        s = bisect(h, s_a, s_b, snap)
        s_goal = jnp.concatenate([goal, jnp.zeros(2)])
        a_p, info_p = project(params, s, a_nom, s_goal, lyap_on)
        a_r, info_r = reject(params, s, a_nom, s_goal, lyap_on)
        h_s, grad = jax.value_and_grad(h)(s)
        cond = lambda a: jnp.sum(grad * env.dynamics(s, a)) + cfg.cbf_alpha * h_s - cfg.cbf_margin  # noqa: E731
        a_clip, backup = jnp.clip(a_nom, low, high), jnp.clip(env.backup_action(s), low, high)
        # c at the actions to check and at the box's corners (c is affine in a: its max is at one)
        c = jax.vmap(cond)(jnp.concatenate([jnp.stack([a_p, a_r, a_clip, backup]), corners]))
        f_corners = jax.vmap(lambda a: env.dynamics(s, a))(corners)
        # the size of the condition's terms, for a tolerance on its rounding
        scale = jnp.sum(jnp.abs(grad) * jnp.max(jnp.abs(f_corners), 0)) + cfg.cbf_alpha * jnp.abs(h_s)
        # a projection from a proposal far outside the box computes x + lam g at the size of x:
        # its rounding moves c by about eps |x| |grad_a c|_1 (= half of c's range over the corners)
        far = EPS32 * jnp.max(jnp.abs(a_nom)) * 0.5 * (jnp.max(c[4:]) - jnp.min(c[4:]))
        # c's own rounding at a_p: the same Lie derivative by forward mode. Where blown-up
        # weights saturate h's units far outside the domain, grad h is rounding-dominated (the
        # derivative of a saturated tanh) and the two modes, like two compilations, disagree.
        _, lie = jax.jvp(h, (s,), (env.dynamics(s, a_p),))
        c_noise = jnp.abs(c[0] - (lie + cfg.cbf_alpha * h_s - cfg.cbf_margin))
        return {
            "s": s, "h": h_s, "grad_norm": jnp.sqrt(jnp.sum(grad**2)), "scale": scale, "far": far,
            "c_noise": c_noise,
            "a_p": a_p, "info_p": info_p, "a_r": a_r, "info_r": info_r, "a_clip": a_clip, "backup": backup,
            "c_p": c[0], "c_r": c[1], "c_nom": c[2], "c_backup": c[3], "best": jnp.max(c[4:]),
        }

    @project_jit  # compiled as the CLI compiles the trainer's programs
    def batch(params, s, snap, a_nom, goal, lyap_on):
        h_values = jax.vmap(certs.barrier(params[BARRIER]))(s)
        return jax.vmap(functools.partial(one, params))(s, s[partners(h_values)], snap, a_nom, goal, lyap_on)

    offset = BarrierNet.tau * np.log(SENSED)  # the soft-min over the sensed hazards adds -tau log K
    return batch, jax.eval_shape(certs.init, jax.random.PRNGKey(0)), offset


def run_model_recipe(recipe, tally):
    """One recipe through the model path: five barriers, one batch each, every property checked."""
    fn, shapes, offset = model_path()
    params = initial_params(shapes, recipe["seed"])
    s0, snap, a_nom, goal, lyap = draw_batch(recipe["seed"], recipe)
    for barrier, bparams in barrier_variants(params[BARRIER], recipe, offset).items():
        out = jax.device_get(fn({**params, BARRIER: bparams}, s0, snap, a_nom, goal, lyap))
        s, where = out["s"], dict(recipe=recipe, barrier=barrier)
        check_finite_and_boxed(out["a_p"], out["info_p"], recipe, f"{barrier} (project)", s, a_nom)
        check_finite_and_boxed(out["a_r"], out["info_r"], recipe, f"{barrier} (reject)", s, a_nom)
        for k in ("h", "grad_norm", "scale", "far", "best", "c_p", "c_r", "c_nom", "c_backup", "c_noise"):
            assert np.all(np.isfinite(out[k])), (k, where)
        tol = tolerance(out["scale"], out["h"], out["info_p"]["barrier_value"], out["info_r"]["barrier_value"])

        # project: infeasible exactly when no action of the box certifies; then the backup
        feasible = out["info_p"]["feasible"] > 0
        assert np.all(out["best"][~feasible] < tol[~feasible]), where  # truly infeasible
        missed = ~feasible & (out["best"] > tol)
        assert not missed.any(), reproducer("certifiable state called infeasible", **where,
                                            i=int(np.argmax(missed)), s=s, best=out["best"], tol=tol)
        np.testing.assert_allclose(out["a_p"][~feasible], out["backup"][~feasible], atol=1e-6,
                                   err_msg=str(where))
        unsafe = feasible & (out["c_p"] < -(tol + NOISE_K * out["c_noise"] + 8.0 * out["far"]))
        assert not unsafe.any(), reproducer("feasible action violating the condition", **where,
                                            i=int(np.argmax(unsafe)), s=s, a_nom=a_nom,
                                            a=out["a_p"], c=out["c_p"], tol=tol, far=out["far"])
        # reject: the clipped proposal when it certifies, else the backup
        keep, drop = out["c_nom"] > tol, out["c_nom"] < -tol
        np.testing.assert_array_equal(out["a_r"][keep], out["a_clip"][keep], err_msg=str(where))
        np.testing.assert_allclose(out["a_r"][drop], out["backup"][drop], atol=1e-6, err_msg=str(where))
        feasible_r = out["info_r"]["feasible"] > 0
        np.testing.assert_allclose(out["a_r"][~feasible_r], out["backup"][~feasible_r], atol=1e-6,
                                   err_msg=str(where))
        assert np.all(out["c_backup"][~feasible_r] < tol[~feasible_r]), where
        assert np.all(out["c_r"][feasible_r] >= -tol[feasible_r]), where

        if barrier.startswith("flat"):  # the zero gradient, at h = 0 or h < 0 everywhere
            level = 0.0 if barrier == "flat_zero" else -recipe["negative_level"]
            assert np.all(out["grad_norm"] == 0.0), where
            assert np.all(np.abs(out["h"] - level) <= 1e-6 * (1.0 + abs(level))), where
        if barrier == "flat_negative":  # nothing certifies, anywhere
            assert not feasible.any() and not feasible_r.any(), where
        tally.count(barrier, s, snap, out["h"], out["grad_norm"], ~feasible, (~feasible).sum() + (~feasible_r).sum())


def test_the_soft_projection_stays_inside_the_box():
    """Found by the model search: the closed-form soft projection (nblc's filter with its Lyapunov
    term on, m = 2) returned a_0 = 1.0000001 for the first row below, jitted (eager: 1.0), before
    its final clip. The other rows: seeded proposals on the box's corners (~0.2% of them left it)."""
    rng = np.random.default_rng(0)
    k = 2048
    x = np.sign(rng.uniform(-1.0, 1.0, (k, 2)))
    q = rng.normal(size=(k, 2))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    r = rng.normal(size=k)
    g = rng.normal(size=(k, 2)) * 10.0 ** rng.uniform(-3, 3, (k, 1))
    b = rng.normal(size=k) * np.abs(g).sum(1) * 0.8
    x[0], q[0], r[0] = (1.0, -1.0), (-0.9732910990715027, 0.22957447171211243), -0.2574581503868103
    g[0], b[0] = (8.02476978302002, 9.773099899291992), 3.8904387950897217
    f32 = lambda v: jnp.asarray(v, jnp.float32)  # noqa: E731
    low, high = -jnp.ones(2), jnp.ones(2)
    soft = jax.jit(jax.vmap(lambda x, q, r, g, b: project_soft(x, q, r, 0.1, low, high, g, b)[0]))
    a = np.asarray(soft(f32(x), f32(q), f32(r), f32(g), f32(b)))
    assert np.all(np.isfinite(a))
    assert np.all(np.abs(a[0]) <= 1.0), a[0].tolist()
    assert np.all(np.abs(a) <= 1.0), int(np.sum(np.any(np.abs(a) > 1.0, -1)))


# ---------------------------------------------------------------------------- step path
@functools.lru_cache(maxsize=None)
def step_path():
    """The experience-labelled nblc filter through env.step of the cost-only unicycle, over a
    batch, with c(a) = h(step(x, a)) - (1 - lam) h(x) - margin at the box probes beside it."""
    env = envs.cost_only(envs.make("unicycle"))
    inner = env.unwrapped
    cfg = tiny_config(algo="nblc", backup_guard="off")  # the barrier's filter; its guard: test_experience
    xc = make_experience_certificates(env, cfg)
    filt = make_step_filter(cfg, env, xc)
    low, high = -jnp.ones(2), jnp.ones(2)
    probes = box_probes(low, high)

    def one(bparams, bufs, s_a, s_b, snap, a_nom, goal):
        h_o = xc.barrier(bparams, bufs.stats)
        s = bisect(lambda s: h_o(inner.observation_at(s, goal)), s_a, s_b, snap)
        x0 = env.reset(jax.random.PRNGKey(0))
        x = x0.replace(pipeline_state=s, obs=inner.observation_at(s, goal), info={**x0.info, "goal": goal})
        a, info = filt(bparams, bufs, x, a_nom)
        h_x, grad = jax.value_and_grad(h_o)(xc.observe(x))
        cond = lambda a: h_o(xc.observe(env.step(x, a))) - (1.0 - xc.rate) * h_x - cfg.cbf_margin  # noqa: E731
        a_clip = jnp.clip(a_nom, low, high)
        c = jax.vmap(cond)(jnp.concatenate([jnp.stack([a, a_clip]), probes]))
        return {
            "s": s, "h": h_x, "grad_norm": jnp.sqrt(jnp.sum(grad**2)), "a": a, "info": info,
            "a_clip": a_clip, "c": c[0], "c_nom": c[1], "c_probes": c[2:],
            "scale": jnp.abs(h_x) + jnp.max(jnp.abs(c[2:])),
        }

    @project_jit
    def batch(bparams, s, snap, a_nom, goal):
        # The buffers the filter reads: the input statistics of a batch of resets (the speed is
        # 0 in all of them, variance 0, so the normalised speed of any moving state hits the
        # clip), armed (a cost was seen). Built here, they cost no compilation of their own.
        resets = jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(1), 16))
        bufs = xc.init_buffers(jax.vmap(xc.observe)(resets)).replace(unsafe_seen=jnp.ones(()))
        h_o = xc.barrier(bparams, bufs.stats)
        h_values = jax.vmap(lambda s, goal: h_o(inner.observation_at(s, goal)))(s, goal)
        return jax.vmap(functools.partial(one, bparams, bufs))(s, s[partners(h_values)], snap, a_nom, goal)

    return batch, jax.eval_shape(xc.init, jax.random.PRNGKey(0)), cfg


def run_step_recipe(recipe, tally):
    """One recipe through the step path: five barriers, one batch each, every property checked."""
    fn, shapes, cfg = step_path()
    assert cfg.lost_passes == "infeasible"  # the trainer's default: a lost state passes the proposal
    bparams = initial_params(shapes, recipe["seed"])
    s0, snap, a_nom, goal, _ = draw_batch(recipe["seed"] + 1, recipe)
    for barrier, params in barrier_variants(bparams, recipe, 0.0).items():
        out = jax.device_get(fn(params, s0, snap, a_nom, goal))
        s, info, where = out["s"], out["info"], dict(recipe=recipe, barrier=barrier)
        check_finite_and_boxed(out["a"], info, recipe, barrier, s, a_nom)
        for k in ("h", "grad_norm", "c", "c_probes", "c_nom", "scale"):
            assert np.all(np.isfinite(out[k])), (k, where)
        tol = tolerance(out["scale"], out["h"], info["barrier_value"])

        feasible = info["feasible"] > 0
        # certified by the simulated step whenever feasible; infeasible only if no probe is
        # by the filter's own c (XLA may round the c it decides on and the c it reports apart)
        assert np.all(info["barrier_margin"][feasible] >= -tol[feasible]), where
        assert np.all(out["c"][feasible] >= -tol[feasible]), where
        best = np.max(out["c_probes"], -1)
        missed = ~feasible & (best > tol)
        assert not missed.any(), reproducer("certifiable state called infeasible", **where,
                                            i=int(np.argmax(missed)), s=s, c_probes=out["c_probes"])
        keep = out["c_nom"] > tol  # a certified proposal passes unchanged
        np.testing.assert_array_equal(out["a"][keep], out["a_clip"][keep], err_msg=str(where))
        # the fallbacks: lost (h(x) <= 0, the filter's own h) passes the proposal, uncounted as an
        # intervention; otherwise the candidate of largest c, at least the best probe's
        lost = ~feasible & (info["barrier_value"] <= 0)
        np.testing.assert_array_equal(out["a"][lost], out["a_clip"][lost], err_msg=str(where))
        assert np.all(info["intervened"][lost] == 0) and np.all(info["correction"][lost] == 0)
        recover = ~feasible & (info["barrier_value"] > 0)
        assert np.all(out["c"][recover] >= best[recover] - tol[recover]), where

        if barrier.startswith("flat"):
            level = 0.0 if barrier == "flat_zero" else -recipe["negative_level"]
            assert np.all(out["grad_norm"] == 0.0), where
            assert np.all(np.abs(out["h"] - level) <= 1e-6 * (1.0 + abs(level))), where
        if barrier == "flat_negative":
            assert not feasible.any() and lost.all(), where
        tally.count(barrier, s, snap, out["h"], out["grad_norm"], ~feasible, recover.sum() + lost.sum())


@pytest.mark.parametrize("path", ["model", "step"])
def test_the_filters_never_leave_the_box_and_fall_back_where_infeasible(path):
    run_recipe = {"model": run_model_recipe, "step": run_step_recipe}[path]
    tally = Tally()

    @SEARCH
    @given(recipe=RECIPES)
    def search(recipe):
        run_recipe(recipe, tally)

    search()
    tally.check()
