import json

import numpy as np

from experiments import parity as parity_cli


def test_small_parity_study(tmp_path):
    res = parity_cli.run(["slower", "idle"], "shipped", episodes=128, highway_episodes=8,
                         seed=0, highway_envs=4, progress=False)
    slower, idle = res["policies"]["slower"], res["policies"]["idle"]
    assert slower["episodes"] == {"fast": 128, "ref": 8}
    # Always SLOWER settles at 20 m/s on both backends; IDLE crashes almost always on both.
    assert abs(slower["mean_speed"]["diff"]) < 0.2
    assert slower["crash_rate"]["agree"]
    assert idle["crash_rate"]["fast"] > 0.8 and idle["crash_rate"]["ref"] > 0.6
    assert idle["crash_rate"]["agree"]
    feats = {(r["row"], r["feature"]): r for r in res["reset_obs"]}
    assert len(feats) == 20
    # The ego starts at 25 m/s on both (vx = 25 / 80) and x ≈ 150 m / 200 on both.
    assert feats[(0, "vx")]["fast_mean"] == feats[(0, "vx")]["ref_mean"] == 0.3125
    assert abs(feats[(0, "x")]["diff"]) < 0.02
    for r in range(1, 5):  # cars ahead in single file, ~20-27 m apart, on both backends
        assert abs(feats[(r, "x")]["diff"]) < 0.03
    parity_cli.write_markdown(res, tmp_path / "PARITY.md")
    parity_cli.plot(res, tmp_path / "parity.png")
    assert "| slower | crash_rate |" in (tmp_path / "PARITY.md").read_text()
    assert (tmp_path / "parity.png").stat().st_size > 10_000
    json.dumps(res)  # serialisable as written by the CLI
    assert np.isfinite(slower["return"]["diff"])


def test_parity_runs_are_cached_and_reused(tmp_path):
    a = parity_cli.run(["idle"], "shipped", episodes=64, highway_episodes=2, seed=1,
                       highway_envs=2, progress=False, cache_dir=tmp_path)
    files = sorted(p.name for p in tmp_path.iterdir())
    assert files == ["idle_envpool_n64_slots64_seed1.npz", "idle_highway-env_n2_slots2_seed1.npz"]
    b = parity_cli.run(["idle"], "shipped", episodes=64, highway_episodes=2, seed=1,
                       highway_envs=2, progress=False, cache_dir=tmp_path)
    assert a == b
