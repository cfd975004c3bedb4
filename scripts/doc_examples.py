"""Write the summary.json and log.csv examples of docs/run-folder.md from a real run.

    python scripts/doc_examples.py                  # runs configs/demo.toml (a few seconds), rewrites the examples
    python scripts/doc_examples.py --check          # exit 1 if the doc's examples lack a key / column of a fresh run

The examples live between marker lines in the doc, which this script owns (everything else in the doc is
left as it is):

    <!-- BEGIN summary.json example (scripts/doc_examples.py) -->  ...  <!-- END summary.json example -->
    <!-- BEGIN log.csv example (scripts/doc_examples.py) -->       ...  <!-- END log.csv example -->

The values depend on the machine (timings, host) and on the cdsim version; the keys and columns do not, and
tests/test_docs.py checks those against a fresh run. The run goes into a temporary folder, under the name
runs/demo, so that the example's run_dir reads as a user's would.
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import os
import re
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "run-folder.md"
REGIONS = ("summary.json", "log.csv")
#: the longest line of the summary.json example before a nested table is written one key per line
WIDTH = 118


def begin_marker(name: str) -> str:
    return f"<!-- BEGIN {name} example (scripts/doc_examples.py) -->"


def end_marker(name: str) -> str:
    return f"<!-- END {name} example -->"


def region(text: str, name: str) -> tuple[int, int]:
    """(start, end) of the text between the markers of ``name`` (exclusive of the marker lines)."""
    b, e = begin_marker(name), end_marker(name)
    i = text.find(b)
    j = text.find(e)
    if i < 0 or j < 0 or j < i:
        raise SystemExit(f"{name}: markers not found in the doc (expected the lines\n  {b}\n  {e})")
    return i + len(b), j


def replace_region(text: str, name: str, body: str) -> str:
    i, j = region(text, name)
    return text[:i] + "\n" + body.rstrip("\n") + "\n" + text[j:]


def code_block(text: str, name: str, lang: str) -> str:
    """The content of the first ```lang block of region ``name``."""
    i, j = region(text, name)
    m = re.search(rf"^```{lang}[ \t]*\n(.*?)^```[ \t]*$", text[i:j], re.S | re.M)
    if not m:
        raise SystemExit(f"{name} example: no ```{lang} block between its markers")
    return m.group(1)


# ----------------------------------------------------------------------------------------------- formatting
def _short(x):
    """Floats to 4 significant digits (the values are an illustration, they vary with the machine)."""
    if isinstance(x, float):
        return float(f"{x:.4g}")
    if isinstance(x, dict):
        return {k: _short(v) for k, v in x.items()}
    if isinstance(x, list):
        return [_short(v) for v in x]
    return x


def _dump(v) -> str:
    return json.dumps(v, ensure_ascii=False)


def _pack(pairs: list[str], indent: str, width: int = WIDTH) -> list[str]:
    """``pairs`` (dumped items, separators to be added) greedily packed into lines of at most ``width``
    characters where possible; commas between the items."""
    lines, cur = [], ""
    for n, item in enumerate(pairs):
        piece = item + ("," if n < len(pairs) - 1 else "")
        if cur and len(indent) + len(cur) + 1 + len(piece) > width:
            lines.append(indent + cur)
            cur = piece
        else:
            cur = f"{cur} {piece}" if cur else piece
    lines.append(indent + cur)
    return lines


def _dict_block(d: dict, indent: str, head: str, tail: str) -> list[str]:
    """``head`` + '{' + the items of ``d`` packed into lines + '}' + ``tail``."""
    pairs = [f"{_dump(k)}: {_dump(v)}" for k, v in d.items()]
    if head:  # "key": { on its own line, the items below
        return [f"{indent}{head}{{", *_pack(pairs, indent + "  "), f"{indent}}}{tail}"]
    lines = _pack(pairs, indent + " ")
    lines[0] = indent + "{" + lines[0][len(indent) + 1:]
    lines[-1] += "}" + tail
    return lines


def format_summary(summary: dict) -> str:
    """summary.json, every key of it: one top-level key per line; a table, or a list of tables, that does not
    fit on one line is packed into lines of at most WIDTH characters (floats shortened)."""
    s = _short(summary)
    lines = ["{"]
    items = list(s.items())
    for n, (k, v) in enumerate(items):
        comma = "," if n < len(items) - 1 else ""
        one = f"  {_dump(k)}: {_dump(v)}{comma}"
        if len(one) <= WIDTH or not isinstance(v, (dict, list)):
            lines.append(one)
        elif isinstance(v, dict):
            lines += _dict_block(v, "  ", f"{_dump(k)}: ", comma)
        else:
            lines.append(f"  {_dump(k)}: [")
            for m, vv in enumerate(v):
                c = "," if m < len(v) - 1 else ""
                lines += _dict_block(vv, "    ", "", c) if isinstance(vv, dict) else [f"    {_dump(vv)}{c}"]
            lines.append("  ]" + comma)
    lines.append("}")
    text = "\n".join(lines)
    if json.loads(text) != s:  # still the same JSON
        raise AssertionError("format_summary changed the content")
    return text


def _short_cell(v: str) -> str:
    try:
        f = float(v)
    except ValueError:
        return v
    if re.fullmatch(r"-?\d+", v):
        return v
    return f"{f:.6g}"


def pick_rows(rows: list[dict]) -> list[dict]:
    """The first row, the first remap, the last row of each stage."""
    keep = [0]
    remap = next((k for k, r in enumerate(rows) if "remap" in r["event"]), None)
    if remap is not None:
        keep.append(remap)
    for k, r in enumerate(rows):
        if "stage_end:" in r["event"]:
            keep.append(k)
    return [rows[k] for k in sorted(set(keep))]


def format_log(path: Path) -> tuple[str, int]:
    with open(path, newline="", encoding="utf-8") as f:
        rd = csv.DictReader(f)
        header = list(rd.fieldnames or [])
        rows = list(rd)
    out = io.StringIO()
    w = csv.writer(out, lineterminator="\n")
    w.writerow(header)
    for r in pick_rows(rows):
        w.writerow([_short_cell(r[c]) for c in header])
    return out.getvalue(), len(rows)


# ----------------------------------------------------------------------------------------------- the run
def run_example(case_path: Path, overrides: list[str], workdir: Path) -> Path:
    """Run the case into ``workdir``/runs/demo (run_dir reads ``runs/demo``); returns the run folder."""
    sys.path.insert(0, str(ROOT))
    from cdsim.config import load_case
    from cdsim.run import run_case

    case = load_case(case_path, overrides)
    cwd = os.getcwd()
    os.chdir(workdir)
    try:
        src = os.path.relpath(case_path, ROOT) if case_path.is_relative_to(ROOT) else str(case_path)
        res = run_case(case, Path("runs") / "demo", case_source=src, base_dir=case_path.parent,
                       overrides=overrides)
    finally:
        os.chdir(cwd)
    if res.exit_code != 0:
        raise SystemExit(f"the example run did not complete: exit {res.exit_code} {res.message}")
    return workdir / "runs" / "demo"


def _fill(text: str) -> str:
    import textwrap

    return textwrap.fill(text, width=110, break_long_words=False, break_on_hyphens=False) if text else ""


def summary_body(run: Path, command: str) -> str:
    s = json.loads((run / "summary.json").read_text(encoding="utf-8"))
    st = s.get("stages", [])
    note = ""
    if len(st) >= 2 and all(k in st[0]["strain"] for k in ("xx", "xy", "yy")):
        c, h = st[0]["strain"], st[1]["strain"]
        fxy = (1 + h["xx"]) * c["xy"] + h["xy"] * (1 + c["yy"])
        a, b = st[1]["name"], st[0]["name"]

        def one_plus(x: float) -> str:
            return f"(1 + {x:.4f})" if x >= 0 else f"(1 − {-x:.4f})"

        note = (f"`final.strain` is counted from the run start, `stages[].strain` from each stage's start: "
                f"F = F_{a} F_{b}, both upper triangular, so `final.strain.xy` = F_xy = (1 + ε_xx of {a}) "
                f"ε_xy of {b} + ε_xy of {a} (1 + ε_yy of {b}) = {one_plus(h['xx'])} × {c['xy']:.4f} + "
                f"{h['xy']:.4f} × {one_plus(c['yy'])} = {fxy:.4f} (summary.json: {s['final']['strain']['xy']:.4f}).")
    intro = (f"From the demo (`{command}`), written by `python scripts/doc_examples.py` (floats shortened to 4 "
             f"digits; timings, host and versions are the machine's):")
    return f"{_fill(intro)}\n\n```json\n{format_summary(s)}\n```\n\n{_fill(note)}"


def log_body(run: Path, command: str) -> str:
    text, n = format_log(run / "log.csv")
    intro = (f"The same run's log.csv (`{command}`; written by `python scripts/doc_examples.py`): the header, "
             f"then of its {n} rows the first, the last of each stage and the first remap (floats shortened "
             f"to 6 digits):")
    return f"{_fill(intro)}\n\n```csv\n{text}```\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--doc", type=Path, default=DOC, help="the markdown file with the marked example regions")
    ap.add_argument("--case", type=Path, default=ROOT / "configs" / "demo.toml")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                    help="override for the example run (as cdsim run --set)")
    ap.add_argument("--check", action="store_true",
                    help="do not write: exit 1 if the doc's keys / columns differ from a fresh run's")
    a = ap.parse_args(argv)
    case_path = a.case.absolute()
    text = a.doc.read_text(encoding="utf-8")
    for name in REGIONS:
        region(text, name)  # the markers exist before anything runs
    shown = os.path.relpath(case_path, ROOT) if case_path.is_relative_to(ROOT) else str(case_path)
    command = " ".join(["cdsim run", shown, "-o runs/demo", *(f"--set {o}" for o in a.overrides)])
    with tempfile.TemporaryDirectory(prefix="cdsim_doc_examples_") as tmp:
        run = run_example(case_path, a.overrides, Path(tmp))
        if a.check:
            problems = check_doc(text, run)
            for p in problems:
                print(p, file=sys.stderr)
            return 1 if problems else 0
        text = replace_region(text, "summary.json", summary_body(run, command))
        text = replace_region(text, "log.csv", log_body(run, command))
    a.doc.write_text(text, encoding="utf-8")
    print(f"wrote the summary.json and log.csv examples into {a.doc}")
    return 0


# ----------------------------------------------------------------------------------------------- checking
def key_paths(x, prefix: str = "") -> set[str]:
    """Every key path of a JSON value: dict keys dotted, list items as [] (the union over the items)."""
    out = set()
    if isinstance(x, dict):
        for k, v in x.items():
            p = f"{prefix}.{k}" if prefix else k
            out.add(p)
            out |= key_paths(v, p)
    elif isinstance(x, list):
        for v in x:
            if isinstance(v, (dict, list)):
                out |= key_paths(v, prefix + "[]")
    return out


def check_doc(text: str, run: Path) -> list[str]:
    """What the doc's examples lack or have too many of, against the run folder ``run``."""
    problems = []
    doc_summary = json.loads(code_block(text, "summary.json", "json"))
    fresh = json.loads((run / "summary.json").read_text(encoding="utf-8"))
    # final.h is a d x d list of numbers: no keys below it
    missing = sorted(key_paths(fresh) - key_paths(doc_summary))
    extra = sorted(key_paths(doc_summary) - key_paths(fresh))
    if missing:
        problems.append(f"summary.json example: keys of a fresh run missing from the doc: {', '.join(missing)}")
    if extra:
        problems.append(f"summary.json example: keys not in a fresh run: {', '.join(extra)}")
    header = next(csv.reader(io.StringIO(code_block(text, "log.csv", "csv"))))
    with open(run / "log.csv", newline="", encoding="utf-8") as f:
        fresh_header = next(csv.reader(f))
    if header != fresh_header:
        problems.append(f"log.csv example: the header differs from a fresh run's: missing "
                        f"{sorted(set(fresh_header) - set(header))}, extra {sorted(set(header) - set(fresh_header))}"
                        + (", order differs" if set(header) == set(fresh_header) else ""))
    return problems


if __name__ == "__main__":
    raise SystemExit(main())
