"""How results look in print: display names of runs, tables in CSV, Markdown and LaTeX, figures in
PNG (200 dpi) and PDF, and the one offline page ``results/index.html`` that shows them all.
"""

from __future__ import annotations

import html
import os
from dataclasses import dataclass, field
from pathlib import Path

import pandas as pd

from robustbench_rl import store

ALGO_NAMES = {"sac": "SAC", "drsac": "DR-SAC", "fqi": "FQI", "rfqi": "RFQI", "cql": "CQL", "ddpg": "DDPG",
              "drsac-accurate": "DR-SAC-Accurate", "d3rlpy-iql": "IQL", "d3rlpy-td3plusbc": "TD3+BC",
              "d3rlpy-bcq": "BCQ", "d3rlpy-bear": "BEAR", "d3rlpy-awac": "AWAC", "d3rlpy-crr": "CRR",
              "d3rlpy-plas": "PLAS", "d3rlpy-rebrac": "ReBRAC", "d3rlpy-calql": "Cal-QL", "d3rlpy-bc": "BC"}
ALGO_ORDER = ("drsac", "sac", "drsac-accurate", "rfqi", "fqi", "cql", "ddpg", "d3rlpy-iql", "d3rlpy-td3plusbc",
              "d3rlpy-bcq", "d3rlpy-bear", "d3rlpy-awac", "d3rlpy-crr", "d3rlpy-plas", "d3rlpy-rebrac",
              "d3rlpy-calql", "d3rlpy-bc")
DPI = 200
WIDE_COLUMNS = 6  # a LaTeX table with more columns is scaled to the text width


def split_label(label: str) -> tuple[str, str | None, str | None]:
    """A run label (``store.run_labels``) as (algorithm key, delta text or None, options text or None):
    'drsac-delta0.5[n_next_samples=8]' -> ('drsac', '0.5', 'n_next_samples=8'). A selection's
    suffix (``@best-nominal:K``, see :func:`split_selection`) is left out."""
    label = split_selection(label)[0]
    options = None
    if label.endswith("]") and "[" in label:
        label, options = label[:-1].split("[", 1)
    delta = None
    if "-delta" in label:
        label, delta = label.rsplit("-delta", 1)
    return label, delta, options


def split_selection(label: str) -> tuple[str, str | None]:
    """A label as (the run label, the selection that chose its model or None for the final model):
    'sac@best-nominal:10' -> ('sac', 'best-nominal:10')."""
    base, at, selection = label.partition("@")
    return (base, selection) if at else (label, None)


def display_name(label: str, tex: bool = False) -> str:
    """The paper's name of a run label, its delta and options in brackets: 'DR-SAC (δ=0.5; m=8)'."""
    algo, delta, options = split_label(label)
    name = ALGO_NAMES.get(algo, algo)
    extras = []
    if delta is not None:
        extras.append(("$\\delta$=" if tex else "δ=") + delta)
    if options:
        extras.append(", ".join(options.split(",")))
    text = f"{name} ({'; '.join(extras)})" if extras else name
    selection = split_selection(label)[1]
    if selection is not None:
        text += f" @{selection}"
    return tex_escape(text, keep_math=True) if tex else text


def sort_key(label: str) -> tuple:
    algo, delta, options = split_label(label)
    rank = ALGO_ORDER.index(algo) if algo in ALGO_ORDER else len(ALGO_ORDER)
    return rank, algo, options or "", float(delta) if delta is not None else -1.0, split_selection(label)[1] or ""


def tex_escape(text: str, keep_math: bool = False) -> str:
    out = []
    math = False
    for ch in str(text):
        if ch == "$" and keep_math:
            math = not math
            out.append(ch)
        elif math:
            out.append(ch)
        elif ch in "&%#_{}":
            out.append("\\" + ch)
        elif ch == "\\":
            out.append(r"\textbackslash{}")
        elif ch in "~^":
            out.append({"~": r"\textasciitilde{}", "^": r"\textasciicircum{}"}[ch])
        elif ch in "±≥≤δ†":
            out.append({"±": r"$\pm$", "≥": r"$\geq$", "≤": r"$\leq$", "δ": r"$\delta$", "†": r"$^\dagger$"}[ch])
        else:
            out.append(ch)
    return "".join(out)


def _cell(v) -> str:
    if isinstance(v, str):
        return v
    if v is None or (isinstance(v, float) and pd.isna(v)):
        return ""
    if isinstance(v, bool):
        return str(v)
    if isinstance(v, float):
        return f"{v:g}"
    return str(v)


def _rows(table: pd.DataFrame, index: bool) -> tuple[list[str], list[list[str]]]:
    names = [n or "" for n in table.index.names] if index else []
    cols = names + [str(c) for c in table.columns]
    rows = []
    for idx, row in table.iterrows():
        idx = (idx if isinstance(idx, tuple) else (idx,)) if index else ()
        rows.append([_cell(i) for i in idx] + [_cell(v) for v in row.to_numpy()])
    return cols, rows


def to_markdown(table: pd.DataFrame, title: str, note: str | None = None, index: bool = True) -> str:
    cols, rows = _rows(table, index)
    lines = [f"# {title}", "", "| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    if note:
        lines += ["", note]
    return "\n".join(lines) + "\n"


def to_latex(table: pd.DataFrame, title: str, note: str | None = None, index: bool = True) -> str:
    """A booktabs ``table`` float (``\\usepackage{booktabs}``), ready for ``\\input``; one wider than
    WIDE_COLUMNS columns is scaled to the text width (``\\usepackage{graphicx}``)."""
    cols, rows = _rows(table, index)
    wide = len(cols) > WIDE_COLUMNS
    lines = ["% generated by robustbench report; needs \\usepackage{booktabs}" + (", graphicx" if wide else ""),
             "\\begin{table}[t]", "\\centering", "\\small", f"\\caption{{{tex_escape(title)}}}"]
    if wide:
        lines.append("\\resizebox{\\linewidth}{!}{%")
    lines += [f"\\begin{{tabular}}{{l{'r' * (len(cols) - 1)}}}",
              "\\toprule", " & ".join(tex_escape(c, keep_math=True) for c in cols) + r" \\", "\\midrule"]
    lines += [" & ".join(tex_escape(c, keep_math=True) for c in r) + r" \\" for r in rows]
    lines += ["\\bottomrule", "\\end{tabular}" + ("}" if wide else "")]
    if note:
        lines.append(f"\\par\\smallskip\\footnotesize {tex_escape(note, keep_math=True)}")
    lines.append("\\end{table}")
    return "\n".join(lines) + "\n"


@dataclass
class Artifact:
    """One figure or table of the report, for index.html: its files, caption and the commands that made it."""

    kind: str  # "figure" | "table"
    title: str
    files: list[Path]
    made_by: list[str]
    note: str | None = None
    table: pd.DataFrame | None = field(default=None, repr=False)


def write_table(tables_dir: Path, name: str, table: pd.DataFrame, title: str, made_by: list[str],
                note: str | None = None, index: bool = True, csv: pd.DataFrame | None = None) -> Artifact:
    """``<name>.csv`` (``csv`` where the numbers should stay apart from the formatted cells), ``.md``, ``.tex``."""
    paths = [tables_dir / f"{name}.{ext}" for ext in ("csv", "md", "tex")]
    store.atomic_write_text(paths[0], (csv if csv is not None else table).to_csv(index=index if csv is None else False))
    store.atomic_write_text(paths[1], to_markdown(table, title, note, index))
    store.atomic_write_text(paths[2], to_latex(table, title, note, index))
    return Artifact("table", title, paths, made_by, note, table if index is False else table.reset_index())


def save_figure(fig, path: Path) -> list[Path]:
    """The figure as ``path`` (PNG, 200 dpi) and the same name in PDF; tight bounds keep an outside legend."""
    import matplotlib.pyplot as plt

    path = Path(path).with_suffix(".png")
    pdf = path.with_suffix(".pdf")
    store.atomic_write(path, lambda p: fig.savefig(p, format="png", dpi=DPI, bbox_inches="tight"))
    store.atomic_write(pdf, lambda p: fig.savefig(p, format="pdf", bbox_inches="tight"))
    plt.close(fig)
    return [path, pdf]


def legend_outside(ax, fontsize: int = 7) -> None:
    handles, labels = ax.get_legend_handles_labels()
    if handles:
        ax.legend(handles, labels, fontsize=fontsize, loc="upper left", bbox_to_anchor=(1.02, 1.0),
                  borderaxespad=0.0, frameon=False)


PAGE_STYLE = """body{font-family:sans-serif;max-width:1100px;margin:2em auto;padding:0 1em;color:#222}
section{margin:2em 0;border-top:1px solid #ccc;padding-top:1em}img{max-width:100%;height:auto}
table{border-collapse:collapse;font-size:85%}td,th{border:1px solid #ccc;padding:2px 6px;text-align:right}
code{background:#f4f4f4;padding:1px 4px;display:block;margin:2px 0;white-space:pre-wrap}.note{color:#555}"""


def write_index(results_dir: Path, artifacts: list[Artifact], notes: list[str], made_by: str) -> Path:
    """``results/index.html``: every figure and table with the commands that made it; relative links,
    no script, no remote resource (it opens from the disk, offline)."""
    results_dir = Path(results_dir)
    path = results_dir / "index.html"

    def rel(p: Path) -> str:
        return html.escape(Path(os.path.relpath(p, results_dir)).as_posix(), quote=True)

    parts = ["<!DOCTYPE html>", '<html lang="en"><head><meta charset="utf-8">',
             "<title>robustbench report</title>", f"<style>{PAGE_STYLE}</style></head><body>",
             "<h1>robustbench report</h1>", f"<p>Made by:</p><code>{html.escape(made_by)}</code>"]
    if notes:
        parts.append("<ul class=\"note\">" + "".join(f"<li>{html.escape(n)}</li>" for n in notes) + "</ul>")
    toc = "".join(f'<li><a href="#a{i}">{html.escape(a.title)}</a></li>' for i, a in enumerate(artifacts))
    parts.append(f"<nav><ol>{toc}</ol></nav>")
    for i, a in enumerate(artifacts):
        parts.append(f'<section id="a{i}"><h2>{html.escape(a.title)}</h2>')
        if a.kind == "figure":
            png = next(p for p in a.files if p.suffix == ".png")
            parts.append(f'<img src="{rel(png)}" alt="{html.escape(a.title, quote=True)}">')
        elif a.table is not None:
            parts.append(a.table.to_html(index=False, na_rep="", escape=True, border=0))
        if a.note:
            parts.append(f'<p class="note">{html.escape(a.note)}</p>')
        links = " | ".join(f'<a href="{rel(p)}">{html.escape(p.name)}</a>' for p in a.files)
        parts.append(f"<p>Files: {links}</p><p>Made by:</p>")
        parts += [f"<code>{html.escape(c)}</code>" for c in a.made_by]
        parts.append("</section>")
    parts.append("</body></html>")
    store.atomic_write_text(path, "\n".join(parts) + "\n")
    return path
