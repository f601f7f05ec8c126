"""The DAG drawn from the stage declarations: a Mermaid diagram and a table (``docs/dag.md``).

``graspforge dag`` prints it; ``graspforge dag --output docs/dag.md`` rewrites the page, and
``tests/test_docs.py`` fails when the page no longer matches the declarations.
"""
from __future__ import annotations

from graspforge import stage as decl

from .registry import producers, stages

__all__ = ["dag_markdown", "mermaid"]

_SHAPE = {"object": ("([", "])"), "frame": ("[", "]"), "dataset": ("[[", "]]")}


def _edges() -> list[tuple[str, str, str]]:
    """(from stage, to stage, label) for every declared dependency."""
    made_by = producers()
    out = []
    for s in stages().values():
        for arg, inp in s.inputs.items():
            if isinstance(inp, (decl.Table, decl.Arrays, decl.Loaded)):
                out.append((inp.stage, s.name, ""))
            elif isinstance(inp, decl.ParamsOf):
                out.append((inp.stage, s.name, "params"))
            elif isinstance(inp, decl.SceneObjects):
                out.append((inp.stage, s.name, "scene objects"))
            elif isinstance(inp, decl.UnitNotes):
                out.append((inp.stage, s.name, "unit notes"))
            elif isinstance(inp, decl.Dataset):
                src = made_by[inp.name].name
                out.append((src, s.name, inp.name + (" (optional)" if inp.optional else "")))
    seen, uniq = set(), []
    for e in out:
        if e not in seen:
            seen.add(e)
            uniq.append(e)
    return uniq


def mermaid() -> str:
    """A ``flowchart LR`` of the stages: rounded = per object, box = per frame, double box =
    dataset stage; edge labels name datasets, params and scene-object reads."""
    lines = ["flowchart LR"]
    groups = {"object": "per object (mesh half)", "frame": "per frame (scene half)",
              "dataset": "per run (models)"}
    for fam, title in groups.items():
        lines.append(f'  subgraph {fam}["{title}"]')
        for s in stages().values():
            if s.per == fam:
                a, b = _SHAPE[fam]
                lines.append(f'    {s.name}{a}"{s.name}"{b}')
        lines.append("  end")
    for a, b, label in _edges():
        lines.append(f"  {a} -->|\"{label}\"| {b}" if label else f"  {a} --> {b}")
    return "\n".join(lines)


def _input_text(inp: decl.Input) -> str:
    name = type(inp).__name__
    arg = getattr(inp, "stage", None) or getattr(inp, "name", None)
    if isinstance(inp, decl.Dataset) and inp.optional:
        return f"{name}({arg}, optional)"
    return f"{name}({arg})" if arg else name


def dag_markdown() -> str:
    """The whole ``docs/dag.md`` page."""
    rows = ["| stage | family | inputs | outputs | params | version | what it does |",
            "|---|---|---|---|---|---|---|"]
    for s in stages().values():
        ins = ", ".join(f"`{k}`: {_input_text(v)}" for k, v in s.inputs.items())
        mod = s.func.__module__.removeprefix("graspforge.")
        rows.append(f"| `{s.name}` | {s.per} | {ins} | {', '.join(s.outputs)} | "
                    f"`{s.params.__name__}` | {s.version} | {s.description} (`{mod}`) |")
    return "\n".join([
        "# The DAG",
        "",
        "Generated from the stage declarations by `graspforge dag --output docs/dag.md`; do not",
        "edit by hand (`tests/test_docs.py` fails when this page and the declarations differ).",
        "",
        "```mermaid",
        mermaid(),
        "```",
        "",
        *rows,
        "",
    ])
