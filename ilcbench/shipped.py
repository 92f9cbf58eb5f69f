"""The experiment configs and example plugin shipped inside the package (``ilcbench/data``),
so that ``pip install ilcbench`` users have them too: ``ilcbench examples DIR`` copies them."""

from __future__ import annotations

import shutil
from pathlib import Path

DATA = Path(__file__).parent / "data"


def shipped_configs() -> dict[str, dict]:
    """name -> {"file", "description"} of every shipped config (from their own text)."""
    out = {}
    for path in sorted((DATA / "configs").glob("*.yaml")):
        description = ""
        for line in path.read_text(encoding="utf-8").splitlines():
            if line.startswith("description:"):
                description = line.partition(":")[2].strip()
                break
        out[path.stem] = {"file": f"configs/{path.name}", "description": description}
    return out


def copy_examples(target: str | Path) -> list[Path]:
    """Copy ``configs/`` and ``examples/`` into ``target`` (never overwriting a file)."""
    target = Path(target)
    written = []
    for folder in ("configs", "examples"):
        for src in sorted((DATA / folder).iterdir()):
            if src.is_file() and not src.name.startswith("."):
                dest = target / folder / src.name
                if dest.exists():
                    continue
                dest.parent.mkdir(parents=True, exist_ok=True)
                shutil.copyfile(src, dest)
                written.append(dest)
    return written
