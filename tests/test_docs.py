"""Docs that stay true: every TOML block and every `cdsim ...` command of README.md and docs/*.md.

The rules (a doc that needs an exception says so where it is, as below):

1. TOML. Every ```toml block parses. What it must validate against depends on what it is:
   - a block with a ``[simulation]`` table is a **full case**: it validates with the case schema as it is;
   - a block with a top-level ``base`` key is a **sweep file**: it validates with its points (``cdsim sweep
     --dry-run`` checks), its ``base`` taken relative to configs/, where the shipped sweep files live;
   - any other block is a **case fragment**: it is merged into configs/demo.toml (tables key by key, the
     fragment's values and arrays, ``[[stages]]`` included, replacing the base's) and the result validates.
   A block that is none of these is fenced ```text, or has the line ``<!-- doc-test: skip -->`` just before
   its fence.
2. Commands. A ``cdsim ...`` command is a line of a ```sh, ```bash, ```console, ```shell or plain ``` block
   (after an optional ``$ `` prompt; ``&&``, ``;``, ``|``, a trailing ``&`` and ``# comments`` split off), or
   an inline code span that starts with ``cdsim `` (tables and prose alike). Every command must name an existing
   (sub)command and only options it has. A synopsis (placeholders in capitals or ``<...>``, ``[optional]``,
   ``a | b``, ``...``) and an inline mention without arguments (``cdsim run``, ``cdsim run --resume``) are
   checked for that; a concrete command is parsed by the click command itself (``make_context``: an unknown
   option, a missing argument or a bad value fails). ``--help`` is never used.
3. The cheap concrete commands also run, from the repository root: ``cdsim validate``; ``cdsim init`` (its
   ``-o`` put into a temporary folder); ``cdsim info`` (on a tiny run instead of the doc's folder); and the
   ``cdsim run`` examples whose doc shows ``error:`` output (bad input, refused before anything runs; ``-o``
   into a temporary folder). The exit code must be 2 when the doc shows ``error:`` lines below the command
   (``$ `` examples), else 0, and every ``error:`` line shown must be one the command prints.
4. The summary.json and log.csv examples of docs/run-folder.md (written by scripts/doc_examples.py between
   its markers) have exactly the keys and columns of a fresh run.
5. The README Quickstart says what the demo's terminal summary prints: the stress ratio and the packing
   fraction over the last half of the shear, with units.
"""

from __future__ import annotations

import copy
import csv
import io
import json
import re
import shlex
import sys
from dataclasses import dataclass, field
from pathlib import Path

import pytest
import typer
import typer.main
from typer.testing import CliRunner

from cdsim.cli import app
from cdsim.config import CaseError, case_from_dict, read_case_dict

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

REPO = Path(__file__).resolve().parents[1]
DOCS = [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))]
SKIP = "<!-- doc-test: skip -->"
SHELL_LANGS = {"sh", "bash", "console", "shell", "shell-session", ""}
TINY = ["particles.count=40", "stages.1.until.strain_xy=0.2"]
ROOT_CMD = typer.main.get_command(app)
try:  # typer >= 0.2x carries its own copy of click
    from typer._click.core import Exit as _ClickExit
    from typer._click.exceptions import UsageError
except ImportError:  # pragma: no cover - typer on top of click
    from click.exceptions import Exit as _ClickExit
    from click.exceptions import UsageError


# ----------------------------------------------------------------------------------------------- extraction
@dataclass
class Block:
    doc: Path
    line: int          # 1-based line of the opening fence
    lang: str
    lines: list[str]
    skip: bool


@dataclass
class Command:
    doc: Path
    line: int
    text: str                                         # one cdsim command, shell operators split off
    output: list[str] = field(default_factory=list)   # the lines a `$ ` example shows below it
    inline: bool = False

    @property
    def where(self) -> str:
        return f"{self.doc.relative_to(REPO)}:{self.line}"


PLACEHOLDER = re.compile(r"<[^>]*>|\b[A-Z][A-Z0-9_]*\b|\$\w+")


def _is_synopsis(text: str) -> bool:
    return bool(re.search(r"[\[\]]|\.\.\.|\s\|\s|\w\|\w", text) or PLACEHOLDER.search(text.replace("cdsim", "")))


FENCE = re.compile(r"^\s*(`{3,}|~{3,})\s*([\w+.-]*)")
SPAN = re.compile(r"(?<!`)`([^`\n]+)`(?!`)")


def blocks_and_prose(doc: Path) -> tuple[list[Block], list[tuple[int, str]]]:
    lines = doc.read_text(encoding="utf-8").splitlines()
    blocks, prose = [], []
    i = 0
    while i < len(lines):
        m = FENCE.match(lines[i])
        if not m:
            prose.append((i + 1, lines[i]))
            i += 1
            continue
        fence, lang = m.group(1), m.group(2).lower()
        j = i + 1
        while j < len(lines) and not lines[j].strip().startswith(fence[0] * len(fence)):
            j += 1
        skip = i > 0 and lines[i - 1].strip() == SKIP
        blocks.append(Block(doc, i + 1, lang, lines[i + 1:j], skip))
        i = j + 1
    return blocks, prose


def _segments(text: str) -> list[str]:
    """The cdsim commands of a shell line: split at && ; || and at | (a shell pipe, unless the line is a
    synopsis, where | separates alternatives), a trailing & dropped, a `# comment` cut."""
    text = re.sub(r"(^|\s)#(?!\S*[\"']).*$", "", text)           # a comment (not a # inside a quoted value)
    parts = re.split(r"\s*(?:&&|\|\||;)\s*", text)
    out = []
    for p in parts:
        p = p.strip().rstrip("&").strip()
        if not _is_synopsis(p) and " | " in p:
            p = p.split(" | ")[0]
        words = p.split()
        while words and re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*=\S*", words[0]):   # VAR=value before the command
            words = words[1:]
        if words[:3] == ["python", "-m", "cdsim"]:
            words = ["cdsim", *words[3:]]
        if words and words[0] == "cdsim":
            out.append(" ".join(words))
    return out


def commands(doc: Path) -> list[Command]:
    blocks, prose = blocks_and_prose(doc)
    out: list[Command] = []
    for b in blocks:
        if b.skip or b.lang not in SHELL_LANGS:
            continue
        current: list[Command] = []
        for k, raw in enumerate(b.lines):
            line = raw.strip()
            prompt = line.startswith("$ ")
            body = line[2:] if prompt else line
            cmds = _segments(body)
            if cmds:
                current = [Command(doc, b.line + 1 + k, c) for c in cmds]
                out += current
            elif prompt:
                current = []
            elif current and line and any(raw.lstrip().startswith("$ ") for raw in b.lines):
                current[-1].output.append(line)     # the output a `$ ` example shows
    for n, line in prose:
        for m in SPAN.finditer(line.replace("\\|", "|")):
            span = m.group(1).strip()
            if span == "cdsim" or not re.match(r"^(\S+=\S*\s+)*(cdsim|python -m cdsim)\s", span):
                continue
            out += [Command(doc, n, c, inline=True) for c in _segments(span)]
    return out


def toml_blocks(doc: Path) -> list[Block]:
    return [b for b in blocks_and_prose(doc)[0] if b.lang == "toml" and not b.skip]


ALL_COMMANDS = [c for d in DOCS for c in commands(d)]
ALL_TOML = [b for d in DOCS for b in toml_blocks(d)]


# ----------------------------------------------------------------------------------------------- rule 1: TOML
def _merge(base: dict, frag: dict) -> dict:
    out = copy.deepcopy(base)
    for k, v in frag.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else copy.deepcopy(v)
    return out


@pytest.mark.parametrize("block", ALL_TOML, ids=[f"{b.doc.relative_to(REPO)}:{b.line}" for b in ALL_TOML])
def test_toml_block(block, tmp_path):
    where = f"{block.doc.relative_to(REPO)}:{block.line}"
    text = "\n".join(block.lines)
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        pytest.fail(f"{where}: the ```toml block does not parse: {e}")
    if "base" in data and "simulation" not in data:
        from cdsim.sweep import SweepInputError, load_sweep, validate_sweep

        base = Path(data["base"])
        data["base"] = str(base if base.is_absolute() else REPO / "configs" / base)
        import tomli_w

        p = tmp_path / "sweep.toml"
        p.write_text(tomli_w.dumps(data))
        try:
            validate_sweep(load_sweep(p, output=tmp_path / "sweep_runs"))
        except SweepInputError as e:
            pytest.fail(f"{where}: the sweep file does not validate: {e.problems}")
        return
    case = data if "simulation" in data else _merge(read_case_dict(REPO / "configs" / "demo.toml"), data)
    try:
        case_from_dict(case)
    except CaseError as e:
        kind = "full case" if "simulation" in data else "case fragment (merged into configs/demo.toml)"
        pytest.fail(f"{where}: the {kind} does not validate: {e.problems}")


# ----------------------------------------------------------------------------------------------- rule 2: commands
def _options(cmd) -> set[str]:
    return {o for p in cmd.params for o in (*p.opts, *p.secondary_opts) if o.startswith("-")}


def _walk(words: list[str]) -> tuple[object, list[str], list[str]]:
    """(the click (sub)command, its name path, the words left for it)."""
    cmd, path, rest = ROOT_CMD, ["cdsim"], list(words[1:])
    while hasattr(cmd, "commands") and rest and not rest[0].startswith("-"):
        sub = cmd.commands.get(rest[0])
        if sub is None:
            raise AssertionError(f"no such command: {' '.join(path)} {rest[0]} (commands: {', '.join(cmd.commands)})")
        cmd, path, rest = sub, [*path, rest[0]], rest[1:]
    return cmd, path, rest


def check_synopsis(text: str) -> None:
    words = PLACEHOLDER.sub(" ", re.sub(r"[\[\]|]|\.\.\.", " ", text.replace("cdsim", "\0", 1))).split()
    words = ["cdsim" if w == "\0" else w for w in words]
    cmd, path, rest = _walk(words)
    known = _options(cmd)
    bad = sorted({w.split("=")[0].rstrip(",") for w in rest if w.startswith("-")} - known)
    assert not bad, f"{' '.join(path)} has no option {', '.join(bad)} (it has {', '.join(sorted(known))})"


def parse_command(text: str) -> tuple[list[str], list[str]]:
    """Parse a concrete command with its click command; returns (name path, argument words)."""
    words = shlex.split(text)
    cmd, path, rest = _walk(words)
    try:
        with cmd.make_context(" ".join(path), list(rest), resilient_parsing=False):
            pass
    except (_ClickExit, typer.Exit) as e:       # an eager option such as --version
        assert e.exit_code == 0, f"exit {e.exit_code}"
    except UsageError as e:
        raise AssertionError(f"{' '.join(path)}: {e.format_message()}") from None
    return path, rest


def _is_reference(c: Command) -> bool:
    """An inline mention of a command and maybe some of its flags (`cdsim run`, `cdsim run --resume`), no
    arguments: it names the command, it is not an invocation."""
    if not c.inline:
        return False
    try:
        _, _, rest = _walk(shlex.split(c.text))
    except (AssertionError, ValueError):
        return False
    return all(w.startswith("-") for w in rest)


@pytest.mark.parametrize("c", ALL_COMMANDS, ids=[f"{c.where}:{c.text[:60]}" for c in ALL_COMMANDS])
def test_command_parses(c):
    try:
        if _is_synopsis(c.text) or _is_reference(c):
            check_synopsis(c.text)
        else:
            parse_command(c.text)
    except AssertionError as e:
        pytest.fail(f"{c.where}: `{c.text}`: {e}")


# ----------------------------------------------------------------------------------------------- rule 3: run them
@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory) -> Path:
    """The demo made tiny (40 disks, shear to gamma = 0.2): for `cdsim info`, the examples and the summary."""
    from cdsim.config import load_case
    from cdsim.run import run_case

    out = tmp_path_factory.mktemp("docs") / "tiny"
    res = run_case(load_case(REPO / "configs" / "demo.toml", TINY), out, case_source="configs/demo.toml",
                   overrides=TINY)
    assert res.exit_code == 0, res.message
    return out


def _cheap(c: Command) -> bool:
    if _is_synopsis(c.text) or _is_reference(c):
        return False
    words = shlex.split(c.text)
    sub = words[1] if len(words) > 1 else ""
    return sub in ("validate", "init", "info") or (sub == "run" and any(o.startswith("error:") for o in c.output))


CHEAP = [c for c in ALL_COMMANDS if _cheap(c)]


def _with_output(rest: list[str], target: Path) -> list[str]:
    """``rest`` with its -o / --output value replaced by ``target`` (added when absent)."""
    out, k, found = [], 0, False
    while k < len(rest):
        if rest[k] in ("-o", "--output"):
            out += [rest[k], str(target)]
            k += 2
            found = True
            continue
        if rest[k].startswith("--output="):
            out.append(f"--output={target}")
            found = True
        else:
            out.append(rest[k])
        k += 1
    return out if found else [*out, "-o", str(target)]


@pytest.mark.parametrize("c", CHEAP, ids=[f"{c.where}:{c.text[:60]}" for c in CHEAP])
def test_cheap_command_runs(c, tiny_run, tmp_path, monkeypatch):
    monkeypatch.chdir(REPO)
    path, rest = parse_command(c.text)
    sub = path[1]
    if sub in ("init", "run"):
        rest = _with_output(rest, tmp_path / ("case.toml" if sub == "init" else "run"))
    if sub == "info":
        k = next(i for i, w in enumerate(rest) if not w.startswith("-"))
        name = Path(rest[k]).name
        rest[k] = str(tiny_run / name) if name in ("checkpoint.h5", "case.toml", "failed_state.h5") else str(tiny_run)
    r = CliRunner().invoke(app, [sub, *rest])
    printed = r.output
    try:
        printed += r.stderr
    except ValueError:  # stderr mixed into output (older click)
        pass
    shown = [o for o in c.output if o.startswith("error:")]
    want = 2 if shown else 0
    assert r.exit_code == want, f"{c.where}: `{c.text}` exits {r.exit_code}, the doc implies {want}:\n{printed}"
    lines = {ln.strip() for ln in printed.splitlines()}
    missing = [o for o in shown if o not in lines]
    assert not missing, (f"{c.where}: `{c.text}`: the doc shows\n  " + "\n  ".join(missing)
                         + "\nbut the command prints\n  " + "\n  ".join(sorted(x for x in lines if x)))
    if sub == "init":
        r = CliRunner().invoke(app, ["validate", str(tmp_path / "case.toml")])
        assert r.exit_code == 0, f"{c.where}: the case `{c.text}` writes does not validate: {r.output}"


# ----------------------------------------------------------------------------------------------- rule 4: examples
def _doc_examples():
    from helpers import load_script

    return load_script("doc_examples")


def test_run_folder_examples_have_the_keys_and_columns_of_a_fresh_run(tiny_run):
    mod = _doc_examples()
    text = (REPO / "docs" / "run-folder.md").read_text(encoding="utf-8")
    problems = mod.check_doc(text, tiny_run)
    assert not problems, "\n".join(problems) + "\n(rewrite them: python scripts/doc_examples.py)"
    # and the check can fail: a key dropped from the example, a column renamed
    bad = text.replace('"rebuilds": ', '"rebuilt": ', 1)
    assert any("rebuilds" in p for p in mod.check_doc(bad, tiny_run))
    i = text.index("```csv")
    bad = text[:i] + text[i:].replace("wall_time", "walltime", 1)
    assert any("log.csv" in p for p in mod.check_doc(bad, tiny_run))


def test_extraction_finds_what_the_docs_hold():
    """The extraction itself: the Quickstart command, table synopses, `$ ` examples with their error lines."""
    readme = commands(REPO / "README.md")
    assert any(c.text == "cdsim run configs/demo.toml -o runs/demo" and not c.inline for c in readme)
    assert any(c.inline and c.text.startswith("cdsim run CASE [-o DIR]") for c in readme)
    batch = commands(REPO / "docs" / "batch.md")
    assert any(c.output and c.output[0].startswith("error: contact.frictoin") for c in batch)
    with pytest.raises(AssertionError, match="no option --frobnicate"):
        check_synopsis("cdsim run CASE [--frobnicate]")
    with pytest.raises(AssertionError, match="No such option"):
        parse_command("cdsim validate configs/demo.toml --frobnicate")
    with pytest.raises(AssertionError, match="no such command"):
        parse_command("cdsim frobnicate x")


# ----------------------------------------------------------------------------------------------- rule 5: summary
def test_quickstart_summary_prints_the_plateau_with_units(tiny_run):
    """README Quickstart: `cdsim run configs/demo.toml` ends with a summary that prints mu* and phi over the
    last half of the shear, and a unit on every number."""
    from cdsim.run import RunResult, print_summary

    readme = (REPO / "README.md").read_text(encoding="utf-8")
    quick = readme[readme.index("## Quickstart"):readme.index("\n## ", readme.index("## Quickstart") + 5)]
    assert "μ*" in quick and "φ" in quick and "last half" in quick
    summary = json.loads((tiny_run / "summary.json").read_text())
    buf = io.StringIO()
    print_summary(RunResult(0, summary["status"], "", tiny_run, summary), file=buf)
    text = buf.getvalue()
    with open(tiny_run / "log.csv", newline="") as f:
        rows = [r for r in csv.DictReader(f) if r["stage"] == "shear"]
    gamma_end = float(rows[-1]["stage_strain_xy"])
    late = [r for r in rows if float(r["stage_strain_xy"]) >= 0.5 * gamma_end]
    mu = sum(-float(r["stress_xy"]) / float(r["stress_yy"]) for r in late) / len(late)
    phi = sum(float(r["packing_fraction"]) for r in late) / len(late)
    assert f"mu* = tau / sigma_n = {mu:.3f} [–]" in text, text
    assert f"packing fraction phi = {phi:.4f} [–]" in text, text
    assert f"gamma_xy {0.5 * gamma_end:.3f} to {gamma_end:.3f} [–], mean of {len(late)} log rows" in text, text
    assert re.search(r"tau = -sigma_xy = [\d.e+-]+ Pa,  sigma_n = sigma_yy = [\d.e+-]+ Pa", text), text
    # a unit (or a counted noun) after every number of the summary, the paths and the version aside; a list
    # of dimensionless components has its unit in front ("strain [–]: xx ..., yy ...")
    for line in text.splitlines()[2:]:
        for m in re.finditer(r"(?<![\w.])[-+]?\d+(?:\.\d+)?(?:e[-+]?\d+)?(?![\w.])(\s*\S*)", line.split("[–]:")[0]):
            follow = m.group(1).strip()
            assert follow and not re.match(r"^[-+]?\d", follow), f"a number without its unit in: {line!r}"


def test_a_wrong_example_fails(tiny_run, tmp_path, monkeypatch):
    """Rule 3 can fail: an example whose error line is not what cdsim prints, or whose exit code differs."""
    doc = REPO / "docs" / "batch.md"
    wrong_text = Command(doc, 1, "cdsim validate configs/demo.toml --set contact.frictoin=1",
                         output=["error: contact.frictoin: this is not what cdsim says"])
    with pytest.raises(AssertionError, match="the doc shows"):
        test_cheap_command_runs(wrong_text, tiny_run, tmp_path, monkeypatch)
    wrong_code = Command(doc, 1, "cdsim validate configs/demo.toml --set contact.friction=0.1",
                         output=["error: contact.friction: an error that does not happen"])
    with pytest.raises(AssertionError, match="exits 0, the doc implies 2"):
        test_cheap_command_runs(wrong_code, tiny_run, tmp_path, monkeypatch)
