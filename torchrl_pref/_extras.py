"""Optional dependencies: a clear ImportError that names the extra to install."""

from __future__ import annotations

import importlib.util


def require(extra: str, *modules: str) -> None:
    """Raise an ImportError naming ``extra`` if any of ``modules`` is not installed.

    Examples:
        >>> require("core", "torch")  # installed: nothing happens
    """
    missing = [m for m in modules if importlib.util.find_spec(m) is None]
    if missing:
        raise ImportError(
            f"{', '.join(missing)} {'is' if len(missing) == 1 else 'are'} needed here: "
            f"pip install 'torchrl-pref[{extra}]'"
        )
