"""The old name of :mod:`jaxguard.history_aware` (renamed in issue 36 for the stage it is). This
path stays importable and is that very module object, so ``from jaxguard.history import X``,
``jaxguard.history.X`` and a monkeypatch through either name all reach one module."""

import sys

from jaxguard import history_aware as _module

sys.modules[__name__] = _module
