"""Watch an attack: ``python -m experiments.render --help``."""

from __future__ import annotations

import sys
from pathlib import Path

from jaxguard import cli, threats
from jaxguard.studies import pipeline, render

DESCRIPTION = (
    "One seeded highway-env scene driven three times, one strip above the other: the clean "
    "agent, the agent under attack, and the agent under the same attack with the guard (an "
    "alarm stops the episode; marked in red). Rendered headless at every simulator substep "
    "(real time, 5 frames per second on highway-fast), with the clean action, the action "
    "taken and |delta| on each frame, and what the agent believes over what is there: each "
    "vehicle the attack moved is outlined in red where the perturbed observation puts it, "
    "with a line for the velocity it was told, and the caption gives the step's largest "
    "shift in m and m/s. --threat picks what the attacker may touch (paper: everything, "
    "normalised; perception: the other vehicles, in m and m/s; localisation: the ego's "
    "own). --shield R adds a fourth strip: the attacked agent behind the action shield of "
    "radius R (jaxguard.shield), framed orange on each step it overrides the agent. Writes "
    "OUT/attack_<attack>_<eps>.gif (small, for a README; _<threat> after the "
    "budget but for the paper's), .mp4 (H.264; needs pip install -e \".[render]\") and .json "
    "(what each strip did). The scene is the first episode of slot --scene of the evaluation "
    "stream, attacked with the key a sweep uses for it; the guard is fitted and calibrated "
    "as the sweep's (envpool, seconds).")


def main(argv=None) -> int:
    cli.compilation_cache()
    parser = cli.parser_for(render.RenderConfig, "python -m experiments.render", DESCRIPTION,
                            threat=tuple(threats.THREATS))
    parser.add_argument("--out", type=Path, default=Path("results/render"),
                        help="output folder")
    parser.add_argument("--no-mp4", action="store_true",
                        help="write the GIF only (no imageio-ffmpeg needed)")
    args = parser.parse_args(argv)
    with pipeline.cli_errors(parser):  # a bad field: exit 2 naming its flag
        cfg = render.validate(cli.dataclass_from_args(render.RenderConfig, args))
    if not args.no_mp4 and not render.can_write_mp4():
        parser.error('writing MP4 needs the extra: pip install -e ".[render]" (or pass '
                     "--no-mp4)")
    from jaxguard.policy import load_agent

    try:  # the scenario is checked against the policy here, before any work
        policy, _ = load_agent(cfg.policy, cfg.env_id, cfg.env_config)
        render.shield_of(cfg, render.scenario_of(cfg, policy))
    except (FileNotFoundError, ValueError) as e:
        parser.error(str(e))
    cli.writable_or_exit(parser, args.out)
    res = render.run(cfg, policy, args.out, mp4=not args.no_mp4)
    lines = [f"{s['strip']}: {s['outcome']}" for s in res["strips"]]
    print(f"wrote {', '.join(res['files'])} to {args.out} ({res['frames']} frames at "
          f"{res['fps']} fps): " + "; ".join(lines), file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
