"""A Markdown table of an FMU's variables, read from its modelDescription."""
from __future__ import annotations

from fmpy import read_model_description


def variable_table(fmu_path) -> str:
    """One row per variable: name, causality, type, unit, start, min, max, description."""
    md = read_model_description(str(fmu_path))
    lines = ["| name | causality | type | unit | start | min | max | description |",
             "|---|---|---|---|---|---|---|---|"]
    for v in md.modelVariables:
        cells = [f"`{v.name}`", v.causality, v.type, v.unit or "", v.start or "",
                 v.min or "", v.max or "", (v.description or "").replace("|", "\\|")]
        lines.append("| " + " | ".join(str(c) for c in cells) + " |")
    return "\n".join(lines)


def update_readme(readme, fmu_paths) -> None:
    """Replace the table under each README heading "### `NAME.fmu`" by the FMU's own."""
    import re
    from pathlib import Path

    text = Path(readme).read_text()
    for path in map(Path, fmu_paths):
        heading = f"### `{path.name}`\n\n"
        start = text.index(heading) + len(heading)
        end = re.compile(r"\n\n").search(text, start).start()
        text = text[:start] + variable_table(path) + text[end:]
    Path(readme).write_text(text)


if __name__ == "__main__":
    import sys

    update_readme(sys.argv[1], sys.argv[2:])
