"""docs/api.md's examples run, in order, and print what the text says they print."""

from __future__ import annotations

import contextlib
import io
import re
from pathlib import Path

DOC = Path(__file__).resolve().parent.parent / "docs" / "api.md"


def test_api_doc_examples_run() -> None:
    blocks = re.findall(r"```python\n(.*?)```", DOC.read_text(encoding="utf-8"), re.S)
    assert len(blocks) == 3
    scope: dict[str, object] = {}
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        for code in blocks:
            exec(compile(code, str(DOC), "exec"), scope)
    lines = printed.getvalue().splitlines()
    assert lines[0] == "[162, 151, 151]"  # the paper pair's first alarms (docs/paper.md)
    assert lines[1].startswith("[162")
    assert lines[2] == "0.0234"
