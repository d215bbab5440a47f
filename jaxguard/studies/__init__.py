"""The studies: each composes the concept modules into one experiment of the paper.

``pipeline``: what every study stands on (the grids, the seed streams, the guard fitted on the
detector_fit stream and calibrated on the calibration stream, ε50, the noise control, the log
line and the one validation error); ``sweep``: crash rate under attack, the detection experiment
and the guarded agent (the paper's Table 1, Figures 2 and 3); ``detection``: the sweep's detection
stage; ``security``: detector-aware attacks; ``defences``: defences against attackers who know
them; ``parity``: the two simulators compared; ``render``: one scene, watched. Each study has a
documented config dataclass, a ``run(config, ...)`` that returns its results, and the writer of
its report; ``experiments/*.py`` are their command lines.
"""
