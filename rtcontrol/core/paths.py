"""Where the project's files are: the checkout (or install) root and its config/ folder, defined once.

From a checkout (an editable install included) CONFIG_DIR is the checkout's config/, the files one
edits. An installed wheel has no checkout: the same files ship as package data (rtcontrol.defaults,
pyproject.toml [tool.setuptools]), read-only in site-packages; `rtcontrol init-config DIR` copies them
to a folder of one's own, which every command takes as `--config DIR`.
"""

from __future__ import annotations

import shutil
from importlib import resources
from pathlib import Path

from rtcontrol.core.errors import RtControlError

ROOT = Path(__file__).resolve().parents[2]


def _config_dir() -> Path:
    checkout = ROOT / "config"
    # pyproject.toml beside it: a checkout, not some other distribution's config/ in site-packages
    if (ROOT / "pyproject.toml").is_file() and (checkout / "platform.yaml").is_file():
        return checkout
    return packaged_defaults()


def packaged_defaults() -> Path:
    """The default config folder shipped in the package (a plain directory: wheels install unzipped)."""
    return Path(str(resources.files("rtcontrol") / "defaults"))


CONFIG_DIR = _config_dir()


def init_config(dest: Path, *, force: bool = False) -> list[Path]:
    """Copy the default config (CONFIG_DIR) into `dest`; refuses to overwrite a file unless `force`."""
    src = CONFIG_DIR
    files = sorted(p for p in src.rglob("*") if p.is_file() and p.suffix in (".yaml", ".eds"))
    targets = [dest / p.relative_to(src) for p in files]
    existing = [t for t in targets if t.exists()]
    if existing and not force:
        raise RtControlError(f"init-config: {dest} has {len(existing)} of the files already, e.g. {existing[0]} "
                             "(--force overwrites them)")
    for p, t in zip(files, targets, strict=True):
        t.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(p, t)
    return targets
