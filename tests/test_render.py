"""The renderer (jaxguard/studies/render.py, experiments/render.py): headless, every simulator
substep a frame, a playable GIF and MP4 of the expected frame count, and bad input refused."""

import dataclasses
import json

import numpy as np
import pytest
from helpers import SMALL_CHUNK, cli_fails
from PIL import Image

import jaxguard
from experiments import render as render_cli
from jaxguard import files
from jaxguard.studies import render
from jaxguard.studies.sweep_config import SweepConfig

SHORT = ["--steps", "3", "--fit-episodes", "20", "--calibration-episodes", "20"]


def _frames_of(strip: dict, steps: int, substeps: int) -> int:
    """The frames a strip must have: the first observation, then every substep of each step
    it drove; an alarm holds its frame for one second instead of the step."""
    if strip["alarm_at"] is not None:
        return 1 + substeps * strip["alarm_at"] + substeps
    driven = steps
    if strip["outcome"].startswith("CRASHED at step "):
        driven = int(strip["outcome"].split()[-1]) + 1
    return 1 + substeps * driven


def test_a_short_episode_renders_to_playable_files(tmp_path, monkeypatch):
    """Under SDL's dummy driver (where highway-env draws nothing, silently) the renderer still
    draws: the frames show the ego car's green."""
    monkeypatch.setenv("SDL_VIDEODRIVER", "dummy")
    out = tmp_path / "r"
    assert render_cli.main(SHORT + ["--out", str(out)]) == 0
    summary = json.loads((out / "attack_speed_0.05.json").read_text())
    assert summary["fps"] == 5 and summary["slot_seed"] == 10_000_000
    per_strip = [_frames_of(s, 3, 5) for s in summary["strips"]]
    assert [s["frames"] for s in summary["strips"]] == per_strip
    assert summary["frames"] == max(per_strip) and summary["strips"][0]["frames"] == 16
    gif = Image.open(out / "attack_speed_0.05.gif")
    assert gif.n_frames == summary["frames"] and gif.size[0] == 480
    import imageio_ffmpeg

    reader = imageio_ffmpeg.read_frames(str(out / "attack_speed_0.05.mp4"))
    meta = next(reader)
    frames = list(reader)
    assert len(frames) == summary["frames"] and meta["fps"] == 5
    first = np.frombuffer(frames[0], np.uint8).reshape(meta["size"][1], meta["size"][0], 3)
    assert first.mean() > 50  # not the black frames of a viewer that draws nothing
    raw = render.drive(jaxguard.load_policy(), "clean", render.RenderConfig(steps=1))
    ego = np.all(raw["frames"][0] == (50, 200, 0), axis=-1)  # highway-env's EGO_COLOR
    assert ego.sum() > 50
    assert not any(p.name.endswith((".part.gif", ".part.mp4")) for p in out.iterdir())


def test_the_belief_is_drawn_over_the_truth(monkeypatch):
    """Row i of the observation is the i-th observed vehicle (its position relative to the
    ego, denormalised, is the simulator's); under ``perception`` the attack moves only other
    vehicles' outlines, under ``localisation`` only the ego's; the moved ones are drawn in
    red (the clean strip has none), and the caption's largest shift is the step's own."""
    monkeypatch.setenv("SDL_VIDEODRIVER", "offscreen")
    from jaxguard import envs, threats

    policy = jaxguard.load_policy()
    cfg = render.RenderConfig(steps=2, threat="perception")
    scn = render.scenario_of(cfg, policy)
    env = envs.make_highway(scn, {"offscreen_rendering": True}, render_mode="rgb_array")
    try:
        obs, _ = env.reset(seed=10_000_000)
        cars = render.observed_vehicles(env)
        assert len(cars) == 5 and cars[0] is env.unwrapped.vehicle
        scale = threats.world_scale()
        for i, v in enumerate(cars[1:], 1):
            rel = np.asarray(v.position) - cars[0].position
            np.testing.assert_allclose(obs[i, :2] * scale[:2], rel, atol=1e-3)
    finally:
        env.close()
    red = np.array(render.RED)
    for threat, rows in (("perception", {1, 2, 3, 4}), ("localisation", {0})):
        cfg = render.RenderConfig(steps=2, threat=threat)
        assert cfg.eps == render.DEFAULT_WORLD_EPS
        # the sweep's attacker under that threat model (its step relative to ε)
        assert render.default_pgd(cfg) == SweepConfig(threat=threat).pgd
        for strip in ("clean", "attacked"):
            run = render.drive(policy, strip, cfg)
            notes = [n for n in run["notes"] if "moved" in n]
            painted = [np.all(f == red, axis=-1).sum() for f in run["frames"][1:]]
            if strip == "clean":
                assert not any(n["moved"] for n in notes) and not any(painted)
                continue
            assert all(n["moved"] and set(n["moved"]) <= rows for n in notes), threat
            assert all(p > 20 for p in painted)
            assert run["largest_shift"]["m"] == max(n["shift_m"] for n in notes) > 0
            assert max(n["shift_m"] for n in notes) <= cfg.eps + 1e-4


def test_the_shielded_strip_takes_the_shields_actions(monkeypatch):
    """``--shield R``: the fourth strip drives the attacked agent behind the shield; on each
    step the action taken is the agent's unless the shield overrode it, and exactly the
    frames of overridden steps are framed orange."""
    monkeypatch.setenv("SDL_VIDEODRIVER", "offscreen")
    cfg = render.RenderConfig(steps=12, threat="perception", eps=1.09, shield=1.09)
    assert render.strips_of(cfg)[-1] == "shielded" and cfg.stem.endswith("_shield1.09")
    run = render.drive(jaxguard.load_policy(), "shielded", cfg)
    notes = [n for n in run["notes"] if "agent" in n]
    assert all((n["action"] != n["agent"]) == n["overrode"] for n in notes)
    assert any(n["overrode"] for n in notes)  # this scene has some
    runs = [{**run, "strip": "shielded"}]
    frames = render.compose(runs, cfg, rho=float("inf"))
    orange = [np.all(f == np.array(render.ORANGE), axis=-1).sum() for f in frames]
    for f, n in zip(orange, run["notes"]):
        assert (f > 100) == bool(n.get("overrode")), (f, n)


def test_an_untargeted_attack_is_drawn_with_its_own_loss(monkeypatch):
    """``--attack mad``: the attacked strip's perturbation is MAD's (inside the ball, moving
    the scene), where the schedule's target is ignored; a learned adversary's file name is
    shortened in the output's name."""
    monkeypatch.setenv("SDL_VIDEODRIVER", "offscreen")
    cfg = render.RenderConfig(steps=3, threat="perception", eps=1.0, attack="mad")
    run = render.drive(jaxguard.load_policy(), "attacked", cfg)
    sizes = [n["delta"] for n in run["notes"] if "delta" in n]
    assert sizes and all(0 < d <= 1.0 + 1e-5 for d in sizes), sizes
    stem = dataclasses.replace(cfg, attack="learned:a/b/paad_e{eps}.msgpack").stem
    assert stem == "attack_learned-paad_e{eps}_1_perception"


@pytest.mark.parametrize("argv, message", [
    (["--eps", "0"], "--eps must be finite and > 0, got 0.0"),
    (["--threat", "radar"], "'radar'"),
    (["--attack", "none"], "--attack must be an attack schedule"),
    (["--attack", "swerve"], "unknown attack 'swerve'"),
    (["--attack", "timed:mad:3"], "--attack must be an attack schedule"),
    (["--attack", "learned:/nowhere/a.msgpack"], "no adversary"),
    (["--scene", "64"], "--scene must lie in [0, 64), got 64"),
    (["--alpha", "0.01", "--calibration-episodes", "20"],
     "--calibration-episodes must be >= 99 for alpha 0.01, got 20"),
    (["--steps", "41"], "--steps must be <= 40"),
    (["--detector", "SVM"], "SVM"),
    (["--shield", "-1"], "--shield must be a finite radius >= 0"),
])
def test_bad_input_is_refused_before_work(argv, message, tmp_path, capsys):
    out = tmp_path / "r"
    cli_fails(render_cli.main, argv + ["--out", str(out)], capsys, message)
    assert not out.exists()


@pytest.mark.slow
def test_the_sweep_embeds_one_rendering_per_attack(tmp_path, monkeypatch):
    """``--render-eps``: a GIF per attack under OUT/render, guarded by the sweep's own first
    guard detector at its per-episode ρ, attacked with the sweep's own PGD settings
    (``--steps``), embedded in REPORT.md; no number moves."""
    from experiments import sweep as sweep_cli

    small = ["--episodes", "2", "--clean-episodes", "4", "--train-samples", "6", "--eps",
             "0,1", "--attacks", "speed", "--slots", "2", "--detectors", "none",
             "--guard-detectors", "KNN", "--calibration-episodes", "20", "--calibrations",
             "per_episode", "--steps", "7", "--no-progress", *SMALL_CHUNK]
    plain, rendered = tmp_path / "plain", tmp_path / "rendered"
    assert sweep_cli.main(small + ["--out", str(plain)]) == 0
    used, make = [], render.make_decide
    monkeypatch.setattr(render, "make_decide", lambda *a, **k: used.append(a) or make(*a, **k))
    assert sweep_cli.main(small + ["--out", str(rendered), "--render-eps", "1"]) == 0
    assert [a[3].steps for a in used] == [7]  # the sweep's attacker, not the paper's default
    res = files.load_results(rendered / "results.json")
    assert [r["attack"] for r in res["renders"]] == ["speed"]
    report = (rendered / "REPORT.md").read_text()
    for r in res["renders"]:
        assert Image.open(rendered / r["gif"]).n_frames > 1
        assert f"]({r['gif']})" in report
        assert r["rho"] == pytest.approx(next(
            g["rho"] for g in res["guarded"] if g["detector"] == "KNN"
            and g["calibration"] == "per_episode" and g["target"] == 0.05))
    base = files.load_results(plain / "results.json")
    for key in ("crash_rate", "guarded", "breaking_point"):
        assert res[key] == base[key]


def test_an_unwritable_out_is_refused_before_work(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    cli_fails(render_cli.main, ["--out", str(blocker / "r")], capsys,
              "--out", "is not a writable folder")
