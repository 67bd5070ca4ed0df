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
