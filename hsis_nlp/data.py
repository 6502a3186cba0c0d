"""Where the shared reference animations live.

The real animations (cat, lion, horse, cube, cylinder) are never copied into
the project: they are read from ``$HSIS_DATA`` if set, else from
``../shared/data`` beside the repository.
"""

import os
from pathlib import Path

_REPO = Path(__file__).resolve().parent.parent

#: rest file and pose glob of each dataset under the data folder
DATASETS = {
    "cat-poses": ("cat-poses.obj", "cat-poses/*.obj"),
    "lion-poses": ("lion-poses.obj", "lion-poses/*.obj"),
    "horse-gallop": ("horse-gallop.obj", "horse-gallop/*.obj"),
    "cube": ("cube.obj", "cube/*.obj"),
    "cylinder": ("cylinder.obj", "cylinder/*.obj"),
}


def data_dir():
    """Return the folder of the shared animations (it may not exist).

    Returns
    -------
    pathlib.Path
        ``$HSIS_DATA`` if that variable is set, else ``../shared/data``
        relative to the repository root.
    """
    env = os.environ.get("HSIS_DATA")
    if env:
        return Path(env).expanduser()
    return _REPO.parent / "shared" / "data"


def dataset_paths(name):
    """Return ``(rest_path, poses_glob)`` of a named shared dataset.

    Parameters
    ----------
    name : str
        One of ``DATASETS``.

    Returns
    -------
    tuple of (pathlib.Path, str)
    """
    if name not in DATASETS:
        from .errors import HsisError

        raise HsisError(
            f"dataset: unknown name {name!r}; expected one of {sorted(DATASETS)}"
        )
    rest, poses = DATASETS[name]
    d = data_dir()
    return d / rest, str(d / poses)
