"""The studies: each composes the concept modules into one experiment of the paper.

``sweep``: crash rate under attack, the detection experiment and the guarded agent (the paper's
Table 1, Figures 2 and 3); ``detection``: the sweep's detection stage; ``security``: detector-aware
attacks; ``parity``: the two simulators compared. The sweep, security and parity studies each
have a documented config dataclass, a ``run(config, ...)`` that returns its results dict, and the
writer of its report; ``experiments/*.py`` are their command lines.
"""
