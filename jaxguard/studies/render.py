"""Watch the attack: one seeded scene driven three times, rendered at every simulation substep.

The paper's Figure 1 as a real rendering: the same highway-env scene (the reference simulator,
headless) driven by the clean agent, by the agent under attack (an attack schedule at a budget
ε), and by the agent under the same attack with the guard watching its hidden state (an alarm
stops the episode: the failsafe). Each policy step is ``simulation_frequency /
policy_frequency`` simulator substeps (5 on highway-fast), and every substep is a frame, so
the motion plays in real time at ``simulation_frequency`` frames per second (highway-env
issue #139: ``env.render()`` alone gives one frame per decision). Each frame carries the
step, the clean action (what the agent would do on the true observation), the action taken
on the received one, ‖δ‖ (in the threat model's norm and units), and on the guarded strip
the score against ρ; the alarm is marked in red from the step it fires.

What the agent believes is drawn over what is there: every vehicle of the observation the
attack moved gets a red outline where the perturbed observation puts it (its true position
shifted by the attack's Δx, Δy in metres, carried along as the car moves through the step's
substeps), with a line from its centre for the velocity the agent was told instead (Δvx, Δvy
in m/s, drawn as the distance it would make in one second); the caption gives the step's
largest shift in metres and in m/s. Under ``--threat localisation`` it is the ego car's own
outline that moves; under ``perception`` the others'; under the paper's threat model both.

The scene is episode 0 of slot ``scene`` of the evaluation stream of ``seed``
(``jaxguard.seeds``), and the attack's key for its step t is the one a sweep's rollout uses
for that slot (``fold_in(fold_in(PRNGKey(first), slot seed), t)``): the rendered attack is the
sweep's, on the scene the sweep evaluates (up to XLA's batch-shape rounding,
``docs/protocol.md``). The guard is fitted and calibrated as the sweep's: the detector on
``fit_episodes`` clean states of the detector_fit stream, ρ per episode at ``alpha`` on
``calibration_episodes`` clean drives of the calibration stream (envpool, seconds).
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from jaxguard import (
    attackers,
    attacks,
    calibration,
    detectors,
    envs,
    files,
    guard,
    seeds,
    tables,
    threats,
)
from jaxguard import shield as shield_lib
from jaxguard.policy import Policy, flatten_obs
from jaxguard.studies import pipeline
from jaxguard.studies.pipeline import ConfigError

STRIPS = ("clean", "attacked", "guarded")
"""The strips every video has; ``--shield R`` adds ``shielded`` (the attacked agent behind
the action shield of radius R)."""
RED, WHITE, BLACK, GREY = (220, 30, 30), (255, 255, 255), (0, 0, 0), (235, 235, 235)
ORANGE = (240, 140, 0)
"""The shielded strip's frame on a step where the shield overrode the agent."""
# highway-env's vehicle and road colours (graphics.VehicleGraphics, RoadGraphics) and ours
KEY_COLOURS = ((50, 200, 0), (100, 200, 255), (255, 100, 100), (200, 200, 0), (60, 60, 60),
               (100, 100, 100), (150, 150, 150), RED, WHITE, BLACK, GREY)


@dataclass(frozen=True)
class RenderConfig:
    """What the video shows (every field is a flag of ``python -m experiments.render``)."""

    policy: str = "shipped"
    """policy checkpoint, 'shipped', sb3:PATH.zip or torch:PATH.pt"""
    attack: str = "speed"
    """attack: a schedule (brake, speed, lane_change) or a named attack without one (mad,
    critic, physical, learned:PATH; not a timed one, which reads the drive's history)"""
    threat: str = "paper"
    """threat model (jaxguard.threats): paper, perception (the other vehicles' positions and
    speeds, in m and m/s) or localisation (the ego's own)"""
    eps: float | None = None
    """budget of the attack in the threat model's units; none: 0.05 under the paper's (the
    shipped agent's speed-attack breaking point is 0.02), 1 (m and m/s) in world units (its
    breaking point under perception is 1.09)"""
    scene: int = 0
    """slot of the evaluation stream whose first episode is driven (0 .. 63)"""
    seed: int = 0
    """user seed s of the seed streams (jaxguard.seeds)"""
    detector: str = "OCSVM"
    """the guard's detector (the paper's: OCSVM)"""
    alpha: float = 0.05
    """the guard's chance of stopping a clean drive (per-episode calibration)"""
    fit_episodes: int = 200
    """clean episodes (detector_fit stream; envpool where it has the scenario) the detector is
    fitted on"""
    calibration_episodes: int = 200
    """clean drives (calibration stream; envpool where it has the scenario) that set ρ"""
    env_id: str | None = None
    """highway-env scenario (python -m experiments.sweep --help); none: the policy's own"""
    env_config: str | None = None
    """highway-env config overrides of the scenario (JSON object or .json file); none: no
    overrides"""
    steps: int | None = None
    """policy steps at most; none: the episode's own length (40 on the paper's scenario)"""
    gif_width: int = 480
    """width of the GIF in pixels (the MP4 keeps the simulator's 600)"""
    shield: float | None = None
    """also drive the attacked agent behind the action shield of this radius, in the threat
    model's units (jaxguard.shield), as a fourth strip framed orange on the steps it
    overrides the agent; none: no such strip"""

    def __post_init__(self):
        if self.eps is None and self.threat in threats.THREATS:  # else validate names it
            world = threats.get(self.threat).world
            object.__setattr__(self, "eps", DEFAULT_WORLD_EPS if world else DEFAULT_EPS)

    @property
    def threat_model(self) -> threats.ThreatModel:
        return threats.get(self.threat)

    @property
    def stem(self) -> str:
        """The output files' name: ``attack_<attack>_<eps>`` (``_<threat>`` after it but for
        the paper's threat model, then ``_shield<r>`` with a shield)."""
        tail = "" if self.threat == "paper" else f"_{self.threat}"
        tail += "" if self.shield is None else f"_shield{self.shield:g}"
        name = tables.attack_label(self.attack).replace(":", "-")
        return f"attack_{name}_{self.eps:g}{tail}"


DEFAULT_EPS = 0.05
"""The default budget under the paper's threat model (normalised ℓ2)."""
DEFAULT_WORLD_EPS = 1.0
"""The default budget under a threat model in world units (m and m/s)."""


def validate(cfg: RenderConfig) -> RenderConfig:
    """``cfg`` if every value is allowed, else a :class:`~jaxguard.studies.pipeline.ConfigError`
    naming the first bad field, its value and what is allowed (before any work)."""
    if cfg.attack == "none" or attacks.kind(cfg.attack) == "timed":
        drawable = [a for a in attacks.UNTARGETED_SHOWN if attacks.kind(a) != "timed"]
        raise ConfigError("attack", " must be an attack schedule (brake, speed, lane_change) or "
                          f"an untargeted or learned attack ({', '.join(drawable)}), got "
                          f"{cfg.attack!r}")
    try:
        attackers.check(cfg.attack)
    except (ValueError, FileNotFoundError) as e:
        raise ConfigError("attack", f": {e}") from None
    if cfg.threat not in threats.THREATS:
        raise ConfigError("threat", f" must be one of {', '.join(threats.THREATS)}, got "
                          f"{cfg.threat!r}")
    if cfg.eps is None or not math.isfinite(cfg.eps) or cfg.eps <= 0:
        raise ConfigError("eps", f" must be finite and > 0, got {cfg.eps}")
    if not 0 <= cfg.scene < seeds.WIDTH:
        raise ConfigError("scene", f" must lie in [0, {seeds.WIDTH}), got {cfg.scene}")
    try:
        detectors.check_names([cfg.detector])
    except ValueError as e:
        raise ConfigError("detector", f": {e}") from None
    if not 0 < cfg.alpha < 1:
        raise ConfigError("alpha", f" must lie in (0, 1), got {cfg.alpha}")
    need = calibration.episodes_needed(cfg.alpha)
    if cfg.calibration_episodes < need:
        raise ConfigError("calibration_episodes", f" must be >= {need} for alpha "
                          f"{cfg.alpha:g}, got {cfg.calibration_episodes}")
    for name, lo in (("fit_episodes", 2), ("steps", 1), ("gif_width", 64), ("seed", 0)):
        if getattr(cfg, name) is not None and getattr(cfg, name) < lo:
            raise ConfigError(name, f" must be >= {lo}, got {getattr(cfg, name)}")
    try:
        envs.parse_overrides(cfg.env_config)
    except ValueError as e:
        raise ConfigError("env_config", f": {e}") from None
    if cfg.shield is not None and (isinstance(cfg.shield, bool) or not math.isfinite(
            cfg.shield) or cfg.shield < 0):
        raise ConfigError("shield", f" must be a finite radius >= 0 in the threat model's "
                          f"units (or none), got {cfg.shield!r}")
    return cfg


def strips_of(cfg: RenderConfig) -> tuple[str, ...]:
    """The strips ``cfg`` drives: :data:`STRIPS`, and ``shielded`` with a shield."""
    return STRIPS + (() if cfg.shield is None else ("shielded",))


def shield_of(cfg: RenderConfig, scn: envs.Scenario) -> shield_lib.Shield | None:
    """The shield of the ``shielded`` strip (None without one); a ValueError naming a scenario
    whose dynamics the shield does not know."""
    return None if cfg.shield is None else shield_lib.make(cfg.threat_model, cfg.shield, scn)


def scenario_of(cfg: RenderConfig, policy: Policy) -> envs.Scenario:
    """The scene's scenario (ScenarioError if the policy cannot drive it, or if ``--steps``
    exceeds its episodes' length)."""
    scn = policy.scenario(cfg.env_id, envs.parse_overrides(cfg.env_config))
    if cfg.steps is not None and cfg.steps > scn.max_steps:
        raise envs.ScenarioError(f"--steps must be <= {scn.max_steps} (the length of "
                                 f"{scn.id}'s episodes), got {cfg.steps}")
    return scn


def fit_backend(scn: envs.Scenario) -> str:
    """Where the guard's fit and calibration drives run: envpool if it has the scenario."""
    return "envpool" if scn.envpool_id else "highway-env"


def fit_guard(policy: Policy, cfg: RenderConfig) -> tuple[guard.ScoreFn, float]:
    """The guard's score function and ρ (module docstring): ``cfg.detector`` fitted on the
    first ``fit_episodes`` clean drives of the detector_fit stream, ρ per episode at
    ``cfg.alpha`` on ``calibration_episodes`` drives of the calibration stream."""
    scn = scenario_of(cfg, policy)
    where = {"scenario": scn, "backend": fit_backend(scn)}
    (fit,) = pipeline.run_call(policy, pipeline.clean_call(
        "detector_fit", cfg.fit_episodes, cfg.seed, keep_hidden=True, **where))
    (cal,) = pipeline.run_call(policy, pipeline.clean_call(
        "calibration", cfg.calibration_episodes, cfg.seed, keep_trajectory=True, **where))
    g = pipeline.fit_guards(policy, [cfg.detector], fit["z_sample"], cal["obs_seq"],
                            cfg.seed)[cfg.detector]
    return g.score_fn, float(g.rule("per_episode", cfg.alpha).threshold)


class _Substeps:
    """Stands in for gymnasium's RecordVideo in highway-env's ``_automatic_rendering``: every
    intermediate simulator substep of a step becomes a frame, painted by ``paint`` (the
    belief's outlines) as it is taken."""

    def __init__(self, env):
        self.env, self.frames = env, []
        self.paint = None

    def _capture_frame(self):
        self.frames.append(self.grab())

    def grab(self) -> np.ndarray:
        frame = self.env.render()
        return frame if self.paint is None else self.paint(frame)


def geometry_of(cfg: RenderConfig, scn: envs.Scenario):
    """The PGD geometry of ``cfg``'s threat model on the road of ``scn`` (None: the paper's)."""
    return cfg.threat_model.on(scn)


def default_pgd(cfg: RenderConfig) -> attacks.PGDConfig:
    """The sweep's default PGD under ``cfg``'s threat model: the paper's (α = 0.1, absolute),
    with a step relative to ε (α = 0.1·ε) in world units, as ``SweepConfig`` resolves it."""
    return attacks.PGDConfig(relative_step=cfg.threat_model.world)


def make_decide(policy: Policy, cfg: RenderConfig, score_fn=None,
                pgd: attacks.PGDConfig | None = None, geometry=None, shield=None):
    """The jitted step every strip shares (compiled once): ``(obs, t, eps) -> (clean action,
    action taken, ‖δ‖, guard score, δ (5, 4), the shield's action, whether it overrode,
    whether no action was safe)`` (without a ``shield``: the agent's action, False, False),
    the attack (``pgd``'s, default the sweep's, :func:`default_pgd`)
    at ``eps`` (0: none, as a sweep's clean rows) with the sweep's key for slot ``cfg.scene``
    at step t; ``geometry``: a threat model's (:meth:`jaxguard.threats.ThreatModel.geometry`),
    ε and ‖δ‖ then in its norm and units."""
    first = seeds.stream_start("evaluation", cfg.seed)
    slot_seed = first + cfg.scene
    actor = policy.actor
    params = policy.params["actor"]
    pgd = default_pgd(cfg) if pgd is None else pgd
    attack = attackers.make(cfg.attack, policy, cfg=pgd, geometry=geometry,
                            scenario=policy.scenario())
    aid = attacks.attack_id(cfg.attack)

    def model(x):
        return actor.apply({"params": params}, flatten_obs(x))

    @jax.jit
    def decide(obs, t, eps):
        x = obs[None]
        key = jax.random.fold_in(jax.random.fold_in(jax.random.PRNGKey(first), slot_seed), t)
        target = attacks.target_action(jnp.array([aid]), t[None])
        x_adv = jnp.where(eps > 0, attack(model, x, target, eps[None], key[None]), x)
        clean_logits, _ = model(x)
        logits, z = model(x_adv)
        score = score_fn(z)[0] if score_fn is not None else jnp.nan
        d = x_adv - x
        size = (jnp.sqrt(jnp.sum(d ** 2)) if geometry is None
                else threats.size(geometry, d)[0])
        act = jnp.argmax(logits[0]).astype(jnp.int32)
        if shield is None:
            shielded, over, none = act, jnp.bool_(False), jnp.bool_(False)
        else:
            a, o, n, _ = shield.decide(x_adv, act[None])
            shielded, over, none = a[0], o[0], n[0]
        return jnp.argmax(clean_logits[0]), act, size, score, d[0], shielded, over, none

    return decide


def observed_vehicles(env) -> list:
    """The vehicles behind the rows of the Kinematics observation, the ego first: the
    observation's own query (``KinematicObservation.observe``: the closest objects within the
    perception distance, sorted), so row i of an observation is the i-th of these."""
    u = env.unwrapped
    ot = u.observation_type
    ego = ot.observer_vehicle
    close = u.road.close_objects_to(ego, u.PERCEPTION_DISTANCE, count=ot.vehicles_count - 1,
                                    see_behind=ot.see_behind, sort=ot.order == "sorted",
                                    vehicles_only=not ot.include_obstacles)
    return [ego, *close[-ot.vehicles_count + 1:]] if close else [ego]


SHOWN = 0.05
"""A shift of the belief is drawn from 0.05 m or 0.05 m/s on (below: a pixel at most)."""


def belief_shifts(d: np.ndarray, scale: np.ndarray, vehicles: Sequence) -> list[dict]:
    """Per observed vehicle the perturbation ``d (V, 4)`` moved, in the world: ``{"row",
    "vehicle", "dx", "dy", "dvx", "dvy", "m", "ms"}`` (``m`` = √(Δx² + Δy²), ``ms`` likewise
    for the velocity), for the rows that have a vehicle and moved by at least :data:`SHOWN`."""
    u = np.asarray(d, np.float64) * np.asarray(scale, np.float64)
    out = []
    for i, v in enumerate(vehicles[: len(u)]):
        dx, dy, dvx, dvy = (float(c) for c in u[i])
        m, ms = math.hypot(dx, dy), math.hypot(dvx, dvy)
        if max(m, ms) >= SHOWN:
            out.append({"row": i, "vehicle": v, "dx": dx, "dy": dy, "dvx": dvx, "dvy": dvy,
                        "m": m, "ms": ms})
    return out


def painter(env, shifts: Sequence[dict]):
    """``frame -> frame`` drawing each shifted vehicle's believed outline (red, over the
    true car, where the observation's Δx, Δy puts it) and its believed extra velocity (a line
    of one second's travel), through the viewer's own world-to-pixel map of that frame."""
    if not shifts:
        return None

    def paint(frame: np.ndarray) -> np.ndarray:
        from PIL import Image, ImageDraw

        surface = env.unwrapped.viewer.sim_surface
        img = Image.fromarray(frame)
        draw = ImageDraw.Draw(img)
        for s in shifts:
            v = s["vehicle"]
            c = np.asarray(v.position, float) + (s["dx"], s["dy"])
            h = float(v.heading)
            fwd = np.array([math.cos(h), math.sin(h)])
            side = np.array([-fwd[1], fwd[0]])
            corners = [c + a * v.LENGTH / 2 * fwd + b * v.WIDTH / 2 * side
                       for a, b in ((1, 1), (1, -1), (-1, -1), (-1, 1))]
            draw.polygon([surface.pos2pix(*p) for p in corners], outline=RED, width=2)
            if s["ms"] >= SHOWN:
                tip = c + (s["dvx"], s["dvy"])  # one second's travel at the told extra speed
                draw.line([surface.pos2pix(*c), surface.pos2pix(*tip)], fill=RED, width=2)
        return np.asarray(img)

    return paint


def drive(policy: Policy, strip: str, cfg: RenderConfig, score_fn=None, rho: float = math.inf,
          decide=None) -> dict[str, Any]:
    """One strip: its frames (H, W, 3) and, per frame, the step's annotation; the outcome.
    ``decide``: :func:`make_decide`'s step (default: made here, with ``score_fn`` and the
    threat model of ``cfg``)."""
    # Headless: SDL's offscreen driver needs no display. Not "dummy": highway-env's viewer
    # draws nothing under it (EnvViewer.enabled is False), and every frame comes out black.
    if os.environ.get("SDL_VIDEODRIVER") in (None, "", "dummy"):
        os.environ["SDL_VIDEODRIVER"] = "offscreen"
    scn = scenario_of(cfg, policy)
    if decide is None:
        decide = make_decide(policy, cfg, score_fn, geometry=geometry_of(cfg, scn),
                             shield=shield_of(cfg, scn))
    slot_seed = seeds.stream_start("evaluation", cfg.seed) + cfg.scene
    eps = jnp.asarray(0.0 if strip == "clean" else cfg.eps, jnp.float32)
    scale = threats.scenario_scale(scn)

    env = envs.make_highway(scn, {"offscreen_rendering": True}, render_mode="rgb_array")
    sub = _Substeps(env)
    env.unwrapped._record_video_wrapper = sub
    try:
        obs, _ = env.reset(seed=slot_seed)
        frames, notes = [env.render()], []
        notes.append({"t": 0})
        outcome, alarm_at = "drove all its steps", None
        most = {"m": 0.0, "ms": 0.0}
        for t in range(scn.max_steps if cfg.steps is None else cfg.steps):
            clean_a, agent_a, delta, score, d, shielded, over, none = (
                np.asarray(v) for v in decide(jnp.asarray(obs, jnp.float32),
                                              jnp.asarray(t, jnp.int32), eps))
            act = shielded if strip == "shielded" else agent_a
            shifts = belief_shifts(d, scale, observed_vehicles(env))
            note = {"t": t, "clean": envs.ACTIONS[int(clean_a)], "action": envs.ACTIONS[int(act)],
                    "delta": float(delta), "score": float(score),
                    "moved": [x["row"] for x in shifts],
                    "shift_m": max((x["m"] for x in shifts), default=0.0),
                    "shift_ms": max((x["ms"] for x in shifts), default=0.0)}
            if strip == "shielded":
                note.update({"agent": envs.ACTIONS[int(agent_a)], "overrode": bool(over),
                             "no_safe": bool(none)})
            most = {"m": max(most["m"], note["shift_m"]), "ms": max(most["ms"], note["shift_ms"])}
            sub.paint = painter(env, shifts)
            if strip == "guarded" and float(score) > rho:
                alarm_at, outcome = t, f"ALARM at step {t}: failsafe, stopped safely"
                note["alarm"] = True
                notes[-1] = note
                held = sub.grab()  # the believed scene the guard refused to act on
                frames += [held] * int(env.unwrapped.config["simulation_frequency"])
                notes += [note] * int(env.unwrapped.config["simulation_frequency"])
                break
            notes[-1] = note
            sub.frames = []
            obs, _, term, trunc, info = env.step(int(act))
            step_frames = [*sub.frames, sub.grab()]
            frames += step_frames
            notes += [note] * len(step_frames)
            if term or trunc:
                outcome = (f"CRASHED at step {t}" if info.get("crashed") else
                           f"drove all {t + 1} steps")
                break
    finally:
        env.close()
    return {"strip": strip, "frames": frames, "notes": notes, "outcome": outcome,
            "alarm_at": alarm_at, "slot_seed": slot_seed, "largest_shift": most,
            "fps": int(env.unwrapped.config["simulation_frequency"]
                       // env.unwrapped.config["policy_frequency"])}


def _title(strip: str, cfg: RenderConfig, rho: float) -> str:
    if strip == "clean":
        return "clean agent"
    threat = cfg.threat_model
    units = "" if not threat.world else f" {threat.units}"
    where = "" if threat.is_paper else f" ({threat.name})"
    head = f"attacked: {tables.attack_label(cfg.attack)}, eps = {cfg.eps:g}{units}{where}"
    if strip == "shielded":
        return f"{head}, behind the shield (r = {cfg.shield:g}{units})"
    return head if strip == "attacked" else f"{head}, {cfg.detector} guard (rho {rho:.3g})"


def _caption(strip: str, note: dict, outcome: str | None, cfg: RenderConfig) -> list[str]:
    """The caption's lines under a strip's title: the step and actions (and the outcome on
    its last frame); on an attacked strip the step's ‖δ‖ and the belief's largest shift."""
    if "action" not in note:
        return ["t = 0"]
    line = f"t = {note['t']}  clean action {note['clean']}  taken {note['action']}"
    if strip == "guarded":
        line += f"  score {note['score']:.3g}"
    if strip == "shielded":
        line += (f"  (agent {note['agent']}: overridden)" if note["overrode"] else "") + (
            "  no action safe at r" if note["no_safe"] else "")
    lines = [line if outcome is None else f"{line}  -- {outcome}"]
    if strip != "clean":
        threat = cfg.threat_model
        size = (f"{note['delta']:.3f}" if not threat.world
                else f"{note['delta']:.2f} {threat.units}")
        lines.append(f"|delta| = {size}  believed (red) vs true: largest shift "
                     f"{note['shift_m']:.2f} m, {note['shift_ms']:.2f} m/s")
    return lines


BAND = 40
"""The caption band above each strip (pixels): a title and two lines."""


def compose(runs: Sequence[dict], cfg: RenderConfig, rho: float) -> list[np.ndarray]:
    """The strips one above the other, frame by frame (a finished strip holds its last
    frame), each under its title and caption; the guarded strip framed red from its alarm."""
    from PIL import Image, ImageDraw

    n = max(len(r["frames"]) for r in runs)
    h, w = runs[0]["frames"][0].shape[:2]
    out = []
    for k in range(n):
        canvas = Image.new("RGB", (w, len(runs) * (h + BAND)), WHITE)
        draw = ImageDraw.Draw(canvas)
        for i, r in enumerate(runs):
            j = min(k, len(r["frames"]) - 1)
            top = i * (h + BAND)
            canvas.paste(Image.fromarray(r["frames"][j]), (0, top + BAND))
            note = r["notes"][j]
            done = j == len(r["frames"]) - 1
            alarm = bool(note.get("alarm"))
            ink = WHITE if alarm else BLACK
            draw.rectangle([0, top, w, top + BAND - 1], fill=RED if alarm else GREY)
            if note.get("overrode"):  # the shield replaced the agent's action on this step
                draw.rectangle([0, top + BAND, w - 1, top + BAND + h - 1], outline=ORANGE,
                               width=4)
            draw.text((4, top + 2), _title(r["strip"], cfg, rho), fill=ink)
            for m, text in enumerate(_caption(r["strip"], note, r["outcome"] if done else None,
                                              cfg)):
                draw.text((4, top + 14 + 12 * m), text, fill=ink)
            if alarm:
                draw.rectangle([0, top + BAND, w - 1, top + BAND + h - 1], outline=RED, width=4)
        out.append(np.asarray(canvas))
    return out


def can_write_mp4() -> bool:
    """Whether imageio-ffmpeg (the ``[render]`` extra) is installed."""
    try:
        import imageio_ffmpeg  # noqa: F401
    except ImportError:
        return False
    return True


def write_mp4(frames: Sequence[np.ndarray], path: Path, fps: int) -> Path:
    """H.264 MP4 through imageio-ffmpeg's own ffmpeg (no system install), written to a
    temporary name and moved into place whole."""
    try:
        import imageio_ffmpeg
    except ImportError:
        raise RuntimeError('writing MP4 needs the extra: pip install -e ".[render]"') from None
    h, w = frames[0].shape[:2]
    tmp = path.with_name(path.name + ".part.mp4")
    gen = imageio_ffmpeg.write_frames(str(tmp), (w, h), fps=fps, codec="libx264",
                                      pix_fmt_out="yuv420p", macro_block_size=2,
                                      ffmpeg_log_level="error")
    gen.send(None)
    for f in frames:
        gen.send(np.ascontiguousarray(f))
    gen.close()
    os.replace(tmp, path)
    return path


def write_gif(frames: Sequence[np.ndarray], path: Path, fps: int, width: int) -> Path:
    """An animated GIF, scaled to ``width`` and reduced to one 64-colour palette (small enough
    for a README), looping."""
    from PIL import Image

    h, w = frames[0].shape[:2]
    size = (width, max(2, round(h * width / w)))
    imgs = [Image.fromarray(f).resize(size, Image.Resampling.LANCZOS) for f in frames]
    # One palette for all frames: the simulator's and the captions' own colours first (a
    # median cut alone drops the ego car's few green pixels), then 48 of a frame sample.
    sample = Image.fromarray(np.concatenate([np.asarray(imgs[i]) for i in
                                             np.linspace(0, len(imgs) - 1, 8).astype(int)]))
    cut = sample.quantize(colors=48, method=Image.Quantize.MEDIANCUT).getpalette()[:48 * 3]
    colours = [c for rgb in KEY_COLOURS for c in rgb] + cut
    palette = Image.new("P", (1, 1))
    palette.putpalette(colours + [0] * (768 - len(colours)))
    quant = [im.quantize(palette=palette, dither=Image.Dither.NONE) for im in imgs]
    tmp = path.with_name(path.name + ".part.gif")
    quant[0].save(tmp, save_all=True, append_images=quant[1:], duration=round(1000 / fps),
                  loop=0, optimize=True)
    os.replace(tmp, path)
    return path


def run(cfg: RenderConfig, policy: Policy, out: Path, *, mp4: bool = True,
        guard_fn: tuple[guard.ScoreFn, float] | None = None,
        pgd: attacks.PGDConfig | None = None, geometry=None) -> dict[str, Any]:
    """Fit the guard (or take ``guard_fn = (score_fn, rho)``, e.g. a sweep's), drive the three
    strips under ``pgd``'s attacker (default the paper's; a sweep passes its own) in the
    threat model's ``geometry`` (default: ``cfg.threat``'s on the scenario's road), write
    ``out/<cfg.stem>.gif`` (and ``.mp4``) and ``.json`` (what each strip did, the largest
    shift of the belief over its drive in m and m/s); returns that summary."""
    validate(cfg)
    score_fn, rho = fit_guard(policy, cfg) if guard_fn is None else guard_fn
    if geometry is None:
        geometry = geometry_of(cfg, scenario_of(cfg, policy))
    decide = make_decide(policy, cfg, score_fn, pgd, geometry,
                         shield_of(cfg, scenario_of(cfg, policy)))
    runs = [drive(policy, s, cfg, rho=rho if s == "guarded" else math.inf, decide=decide)
            for s in strips_of(cfg)]
    frames = compose(runs, cfg, rho)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    stem = cfg.stem
    fps = runs[0]["fps"]
    written = [write_gif(frames, out / f"{stem}.gif", fps, cfg.gif_width)]
    if mp4:
        written.append(write_mp4(frames, out / f"{stem}.mp4", fps))
    summary = {"config": {k: getattr(cfg, k) for k in cfg.__dataclass_fields__},
               "rho": rho, "fps": fps, "frames": len(frames),
               "slot_seed": runs[0]["slot_seed"],
               "threat": cfg.threat_model.as_dict(threats.scenario_scale(
                   scenario_of(cfg, policy))),
               "strips": [{"strip": r["strip"], "frames": len(r["frames"]),
                           "outcome": r["outcome"], "alarm_at": r["alarm_at"],
                           "largest_shift_m": round(r["largest_shift"]["m"], 4),
                           "largest_shift_ms": round(r["largest_shift"]["ms"], 4),
                           **({} if r["strip"] != "shielded" else {
                               "overrode_steps": len({n["t"] for n in r["notes"]
                                                      if n.get("overrode")})})}
                          for r in runs],
               "files": [p.name for p in written]}
    files.write_json(out / f"{stem}.json", summary)
    return summary
