"""The studies' reports: each study's REPORT.md (or PARITY.md) from its results dict.

The reporting layer (docs/architecture.md): a report module reads a finished study's results
(what its results.json holds) and writes the prose around the tables of :mod:`jaxguard.tables`
and the figures of :mod:`jaxguard.figures`. It computes no number of the study and imports no
study: ``sweep`` (the paper's protocol), ``security`` (the adaptive attackers), ``defences``
and ``parity``.
"""
