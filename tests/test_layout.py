"""docs/design.md's layout is one line per module of the package, and every module is on it."""

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_design_lists_every_module_once():
    text = (ROOT / "docs" / "design.md").read_text()
    block = text.split("## Layout", 1)[1].split("```", 2)[1]
    listed = [m.group(1) for line in block.splitlines() if (m := re.match(r"(dbelief/\S+\.py)\s+\S", line))]
    on_disk = sorted(str(p.relative_to(ROOT)) for p in (ROOT / "dbelief").rglob("*.py")
                     if "__pycache__" not in p.parts)
    assert len(listed) == len(set(listed)), "a module is listed twice"
    assert sorted(listed) == on_disk, (
        f"missing from docs/design.md: {sorted(set(on_disk) - set(listed))}; "
        f"listed but absent: {sorted(set(listed) - set(on_disk))}")
