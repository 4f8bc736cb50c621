"""Which optional extra brings which third-party module, for clear missing-extra errors.

The base install is the robot agent alone (pyproject.toml); a command that needs the
simulator, the edge or training names the extra to install instead of a bare traceback.
"""

from __future__ import annotations

# Top-level import name -> the extra of pyproject.toml that installs it.
EXTRA_OF_MODULE = {
    "cv2": "sim",
    "skimage": "sim",
    "torch": "edge",
    "onnxruntime": "edge",
    "scipy": "edge",
    "aiohttp": "edge",
    "plotly": "edge",
    "gymnasium": "train",
    "rich": "edge",
    "matplotlib": "train",
}


def missing_extra(err: ModuleNotFoundError) -> str | None:
    """The extra whose absence raised `err`, or None if it is not one of ours."""
    top = (err.name or "").split(".")[0]
    return EXTRA_OF_MODULE.get(top)


def install_hint(what: str, err: ModuleNotFoundError) -> str:
    """'`what` needs the X extra ...' for an error `missing_extra` knows."""
    extra = missing_extra(err)
    return (
        f"{what} needs the `{extra}` extra (module {err.name!r} is not installed): "
        f"pip install 'sacplanner[{extra}]', or 'sacplanner[train]' for every extra"
    )
