"""The old name of :mod:`jaxguard.consistency_guard` (renamed in issue 36 for the stage it is). This
path stays importable and is that very module object, so ``from jaxguard.consistency import X``,
``jaxguard.consistency.X`` and a monkeypatch through either name all reach one module."""

import sys

from jaxguard import consistency_guard as _module

sys.modules[__name__] = _module
