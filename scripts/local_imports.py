"""Count the project imports made inside functions (rtcontrol, drivers, hil_sim), and list them.

    .venv/bin/python scripts/local_imports.py          # the count and each place, with the comment beside it

Function-local imports hide cycles and start-up cost; the few that stay must earn it (an optional
dependency, keeping a light command light) and say so in a comment on the line or the line above.
"""

from __future__ import annotations

import ast
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("rtcontrol", "drivers", "hil_sim")


def _project(node: ast.Import | ast.ImportFrom) -> bool:
    if isinstance(node, ast.ImportFrom):
        return node.level > 0 or (node.module or "").split(".")[0] in PACKAGES
    return any(a.name.split(".")[0] in PACKAGES for a in node.names)


def main() -> int:
    local, top = [], 0
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            text = path.read_text()
            lines = text.splitlines()
            tree = ast.parse(text)
            typing_only = {id(n) for stmt in tree.body if isinstance(stmt, ast.If) and "TYPE_CHECKING" in ast.unparse(
                stmt.test) for n in ast.walk(stmt)}  # annotations only: never executed, not a hidden import
            for node in ast.walk(tree):
                if isinstance(node, (ast.Import, ast.ImportFrom)) and _project(node):
                    if node.col_offset == 0 or id(node) in typing_only:
                        top += 1
                    else:
                        here = lines[node.lineno - 1]
                        k = node.lineno - 2  # a comment above a block of imports covers the block
                        while k > 0 and lines[k].strip().startswith(("from ", "import ")):
                            k -= 1
                        above = lines[k].strip() if k >= 0 else ""
                        why = here.split("#", 1)[1].strip() if "#" in here else above.lstrip("# ") if above.startswith(
                            "#") else ""
                        local.append(f"{path.relative_to(ROOT)}:{node.lineno}: {here.strip()}  [{why or 'no comment'}]")
    print("\n".join(local))
    print(f"{len(local)} function-local project imports, {top} at module level")
    return 0


if __name__ == "__main__":
    sys.exit(main())
