"""The old name of :mod:`jaxguard.attacked_rollouts` (renamed in issue 36 for the stage it is). This
path stays importable and is that very module object, so ``from jaxguard.campaign import X``,
``jaxguard.campaign.X`` and a monkeypatch through either name all reach one module."""

import sys

from jaxguard import attacked_rollouts as _module

sys.modules[__name__] = _module
