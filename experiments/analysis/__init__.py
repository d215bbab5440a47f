"""One-off analyses behind committed results (each says which): a probe of a defence, or a
summary that reads a results folder. Each is a module with ``main(argv)``; run one as
``python -m experiments.analysis.<name> --help`` (tests/test_analysis.py imports every one
and runs the summaries on the committed folders)."""
