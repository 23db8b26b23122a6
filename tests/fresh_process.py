"""Running a semmap command in a fresh Python process, to see which packages it imports."""

from __future__ import annotations

import ast
import subprocess
import sys


def semmap_imports(argv: list[str], watch: tuple[str, ...], timeout: int = 300) -> list[str]:
    """Run ``semmap ARGV`` in a new interpreter, check that it succeeded, and return which of the
    modules in ``watch`` it had imported by the end (sorted)."""
    code = (
        "import sys\n"
        "from toolkit.cli.main import main\n"
        f"sys.argv = ['semmap', *{argv!r}]\n"
        "try:\n"
        "    main()\n"
        "except SystemExit as e:\n"
        "    assert not e.code, e.code\n"
        f"print('loaded:', sorted(m for m in {watch!r} if m in sys.modules))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=timeout, check=False)
    assert out.returncode == 0, out.stderr[-2000:]
    line = next(ln for ln in out.stdout.splitlines() if ln.startswith("loaded: "))
    return list(ast.literal_eval(line.removeprefix("loaded: ")))
