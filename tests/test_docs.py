"""The documentation stays true to the repository.

* every relative link of README.md, deploy/README.md and docs/**/*.md resolves (file, and heading for a ``#anchor``);
* README.md stays a short user's guide;
* the README's layout table names every package folder, and only folders that exist;
* every `calibration/…`, `devices/…`, `rtc/…`, `tools/…`, `tests/…`, `deploy/…` or `docs/…` file or
  folder quoted in them exists;
* the topic table of docs/protocol.md is the one of ``rtc.transport.keys``, both ways (fixed keys,
  key patterns, and the control verbs the code names), and the only one.

Fast and offline: it reads files and imports one pure module.
"""
from __future__ import annotations

import inspect
import re
from pathlib import Path
from urllib.parse import unquote

import pytest

REPO = Path(__file__).resolve().parents[1]
README = REPO / "README.md"
DOCS = REPO / "docs"
PROTOCOL = DOCS / "protocol.md"
README_MAX_LINES = 260
PACKAGE_ROOTS = ("calibration", "devices", "rtc", "tools")  # every package folder under these is in the table
SOURCE_ROOTS = ("calibration", "devices", "rtc", "tools")  # where control verbs are served and called

FENCE = re.compile(r"^\s*(```|~~~)")
HEADING = re.compile(r"^(#{1,6})\s+(.*?)\s*#*\s*$")
INLINE_LINK = re.compile(r"!?\[(?:[^\]\\]|\\.)*\]\(\s*<?([^)\s>]*)>?(?:\s+(?:\"[^\"]*\"|'[^']*'))?\s*\)")
REFERENCE_LINK = re.compile(r"^\s{0,3}\[[^\]]+\]:\s*<?(\S+?)>?(?:\s+.*)?$")
CODE_SPAN = re.compile(r"(`+)(?:(?!\1).)+?\1")
SCHEME = re.compile(r"^[A-Za-z][A-Za-z0-9+.-]*:")
BACKTICKED = re.compile(r"`([^`]+)`")
CONTROL_CALL = re.compile(r"""\.control\(\s*["']([\w-]+)["']\s*,\s*["']([\w-]+)["']\s*\)""")


def markdown_files() -> list[Path]:
    return [README, REPO / "deploy" / "README.md", *sorted(DOCS.rglob("*.md"))]


def prose_lines(path: Path) -> list[str]:
    """The lines of a Markdown file with fenced code blocks blanked (line numbers kept)."""
    out, fenced = [], False
    for line in path.read_text(encoding="utf-8").splitlines():
        if FENCE.match(line):
            fenced = not fenced
            out.append("")
        else:
            out.append("" if fenced else line)
    return out


def slug(heading: str) -> str:
    """GitHub's anchor of a heading: markup dropped, lower case, punctuation removed, spaces to hyphens."""
    text = re.sub(r"!?\[([^\]]*)\]\([^)]*\)", r"\1", heading)  # a link keeps its text
    text = re.sub(r"<[^>]+>", "", text).replace("`", "")
    text = re.sub(r"[^\w\- ]", "", text.strip().lower())  # \w keeps letters and digits of any script, and _
    return text.replace(" ", "-")


def anchors(path: Path) -> set[str]:
    """Every heading anchor of a Markdown file, with GitHub's -1, -2 … for repeated headings."""
    seen: dict[str, int] = {}
    out = set()
    for line in prose_lines(path):
        m = HEADING.match(line)
        if not m:
            continue
        base = slug(m.group(2))
        n = seen.get(base, 0)
        seen[base] = n + 1
        out.add(base if n == 0 else f"{base}-{n}")
    return out


def links(path: Path) -> list[tuple[int, str]]:
    """(line number, target) of every inline and reference link outside code."""
    found = []
    for number, line in enumerate(prose_lines(path), start=1):
        text = CODE_SPAN.sub("", line)
        found += [(number, m.group(1)) for m in INLINE_LINK.finditer(text)]
        m = REFERENCE_LINK.match(text)
        if m:
            found.append((number, m.group(1)))
    return found


def relative_links() -> list[tuple[Path, int, str]]:
    return [(path, number, target) for path in markdown_files() for number, target in links(path)
            if target and not SCHEME.match(target)]


def table_after(path: Path, heading: str) -> list[list[str]]:
    """The cells of the body rows of the first table under ``heading`` (a whole heading line)."""
    lines = prose_lines(path)
    try:
        start = lines.index(heading)
    except ValueError:
        pytest.fail(f"{path.relative_to(REPO)} has no heading {heading!r}")
    rows: list[list[str]] = []
    for line in lines[start + 1:]:
        if line.startswith("#"):
            break
        if line.lstrip().startswith("|"):
            rows.append([cell.strip() for cell in line.strip().strip("|").split("|")])
        elif rows:
            break
    if len(rows) < 3 or not set(rows[1][0]) <= set("-: "):
        pytest.fail(f"no table with a header and body rows under {heading!r} in {path.relative_to(REPO)}")
    return rows[2:]


def first_code(cell: str) -> str | None:
    m = BACKTICKED.search(cell)
    return m.group(1) if m else None


def expand_braces(key: str) -> list[str]:
    """``a/{b,c}/d`` → ``a/b/d``, ``a/c/d`` (one brace group per key at most)."""
    m = re.search(r"\{([^{}]*)\}", key)
    if not m:
        return [key]
    return [key[:m.start()] + choice.strip() + key[m.end():] for choice in m.group(1).split(",")]


# -- links ---------------------------------------------------------------------------------------

def test_the_documentation_exists():
    assert README.is_file()
    assert PROTOCOL.is_file()
    assert relative_links(), "no relative link found: the link check would check nothing"


@pytest.mark.parametrize("path, line, target", relative_links(),
                         ids=lambda v: str(v.relative_to(REPO)) if isinstance(v, Path) else str(v))
def test_every_relative_link_resolves(path, line, target):
    where = f"{path.relative_to(REPO)}:{line}: link {target!r}"
    file_part, _, anchor = target.partition("#")
    dest = (path.parent / unquote(file_part)).resolve() if file_part else path
    assert dest.exists(), f"{where}: {dest} does not exist"
    assert dest == REPO or REPO in dest.parents, f"{where}: points outside the repository"
    if anchor:
        assert dest.suffix == ".md", f"{where}: an anchor into a file that is not Markdown"
        assert unquote(anchor).lower() in anchors(dest), \
            f"{where}: no heading #{anchor} in {dest.relative_to(REPO)}"


def test_slugs_follow_github():
    assert slug("Why some loops open") == "why-some-loops-open"
    assert slug("The first stage's optical gains, a sensitivity") == "the-first-stages-optical-gains-a-sensitivity"
    assert slug("Zenoh's threads at SCHED_FIFO, 5 kHz") == "zenohs-threads-at-sched_fifo-5-khz"
    assert slug("Lost `rtc/residual` samples (cause not found)") == "lost-rtcresidual-samples-cause-not-found"
    assert slug("Recordings (MCAP)") == "recordings-mcap"


REPO_PATH = re.compile(r"^(?:calibration|devices|rtc|tools|tests|deploy|docs)/(?:[\w.-]+/)*(?:[\w.-]+\.\w+|)$")


def quoted_repo_paths() -> list[tuple[Path, int, str]]:
    """(file, line, path) of every `path` in code spans that names a file or folder of the repository."""
    found = []
    for path in markdown_files():
        for number, line in enumerate(prose_lines(path), start=1):
            for m in CODE_SPAN.finditer(line):
                text = m.group(0).strip("`").strip()
                text = text.split(":", 1)[0]  # `file.py:Name`
                if REPO_PATH.match(text):
                    found.append((path, number, text))
    return found


def test_every_quoted_repository_path_exists():
    quoted = quoted_repo_paths()
    assert quoted, "no `folder/file` quoted: the check would check nothing"
    missing = [f"{p.relative_to(REPO)}:{n}: {text}" for p, n, text in quoted if not (REPO / text).exists()]
    assert not missing, f"the docs quote files or folders that do not exist: {missing}"


# -- the README ----------------------------------------------------------------------------------

def test_readme_is_a_short_guide():
    n = len(README.read_text(encoding="utf-8").splitlines())
    assert n <= README_MAX_LINES, f"README.md has {n} lines (at most {README_MAX_LINES}): move detail to docs/"


def layout_table() -> list[str]:
    rows = table_after(README, "## Layout")
    folders = [first_code(row[0]) for row in rows]
    assert all(folders), f"a layout row without a `folder/` in its first cell: {rows}"
    return [f.rstrip("/") + "/" for f in folders]


def package_folders() -> set[str]:
    """Every folder under PACKAGE_ROOTS (the roots included) that holds a .py file."""
    found = set()
    for root in PACKAGE_ROOTS:
        for folder in [REPO / root, *(REPO / root).rglob("*")]:
            if not folder.is_dir() or any(part.startswith((".", "__")) for part in folder.relative_to(REPO).parts):
                continue
            if any(folder.glob("*.py")):
                found.add(folder.relative_to(REPO).as_posix() + "/")
    return found


def test_layout_table_names_only_folders_that_exist():
    folders = layout_table()
    assert len(folders) == len(set(folders)), f"a folder appears twice in the layout table: {folders}"
    missing = [f for f in folders if not (REPO / f).is_dir()]
    assert not missing, f"the README's layout table names folders that do not exist: {missing}"


def test_layout_table_names_every_package_folder():
    packages = package_folders()
    assert packages, "no package folder found"
    absent = sorted(packages - set(layout_table()))
    assert not absent, f"package folders missing from the README's layout table: {absent}"


# -- the topic table -----------------------------------------------------------------------------

def code_keys() -> tuple[set[str], set[str]]:
    """(fixed keys, key patterns) of ``keys.Topics(keys.ROOT)``.

    A public str attribute or property holding a key (a ``/``, no wildcard) is a fixed key; a
    public method is called with ``<parameter name>`` for each positional parameter, giving a
    pattern such as ``ghost/<node>/config``.
    """
    from rtc.transport import keys

    topics = keys.Topics(keys.ROOT)
    fixed, patterns = set(), set()
    for name in dir(topics):
        if name.startswith("_"):
            continue
        value = getattr(topics, name)
        if isinstance(value, str):
            if "/" in value and "*" not in value:
                fixed.add(value)
        elif inspect.ismethod(value):
            params = [p for p in inspect.signature(value).parameters.values()
                      if p.kind in (p.POSITIONAL_ONLY, p.POSITIONAL_OR_KEYWORD)]
            key = value(*[f"<{p.name}>" for p in params])
            if isinstance(key, str):
                patterns.add(key)
    return fixed, patterns


def table_keys() -> list[str]:
    rows = table_after(PROTOCOL, "## Topics")
    found = [first_code(row[0]) for row in rows]
    assert all(found), f"a topic row without a `key` in its first cell: {rows}"
    return found


def pattern_regex(pattern: str) -> re.Pattern[str]:
    return re.compile("".join("[^/]+" if part.startswith("<") else re.escape(part)
                              for part in re.split(r"(<[^<>/]+>)", pattern)) + "$")


def used_control_keys() -> set[str]:
    """Every ``<root>/<node>/control/<verb>`` the code names with literal node and verb."""
    from rtc.transport import keys

    topics = keys.Topics(keys.ROOT)
    found = set()
    for root in SOURCE_ROOTS:
        for path in (REPO / root).rglob("*.py"):
            for node, verb in CONTROL_CALL.findall(path.read_text(encoding="utf-8")):
                found.add(topics.control(node, verb))
    return found


def listed_keys() -> tuple[set[str], set[str], set[str]]:
    """(fixed keys, patterns, concrete instances of patterns) of the table; braces expanded."""
    fixed, patterns = code_keys()
    listed = table_keys()
    assert len(listed) == len(set(listed)), f"a key appears twice in docs/protocol.md: {listed}"
    table_patterns = {k for k in listed if "<" in k}
    concrete = {key for entry in listed if "<" not in entry for key in expand_braces(entry)}
    instances = {k for k in concrete - fixed if any(pattern_regex(p).match(k) for p in patterns)}
    return concrete - instances, table_patterns, instances


def test_topic_table_has_every_key_of_the_code_and_no_other():
    fixed, patterns = code_keys()
    assert fixed and patterns, "keys.Topics exposes no keys: has its shape changed? update this test"
    table_fixed, table_patterns, _ = listed_keys()
    assert table_fixed == fixed, (f"docs/protocol.md lacks {sorted(fixed - table_fixed)}; "
                                  f"keys.Topics has no {sorted(table_fixed - fixed)}")
    assert table_patterns == patterns, (f"docs/protocol.md lacks {sorted(patterns - table_patterns)}; "
                                        f"keys.Topics builds no {sorted(table_patterns - patterns)}")


def test_topic_table_lists_the_control_verbs_the_code_uses():
    _, patterns = code_keys()
    control = [pattern_regex(p) for p in patterns if "/control/" in p]
    assert control, "keys.Topics has no control(...) key: update this test"
    _, _, instances = listed_keys()
    listed = {k for k in instances if any(c.match(k) for c in control)}
    used = used_control_keys()
    assert used, "no .control(node, verb) call found in the code: has its shape changed? update this test"
    assert listed == used, (f"docs/protocol.md lacks {sorted(used - listed)}; "
                            f"the code never names {sorted(listed - used)}")


def test_topic_table_is_kept_once():
    row_of_keys = re.compile(r"^\s*\|\s*`[^`]*ghost/")
    others = [f"{path.relative_to(REPO)}:{n}" for path in markdown_files() if path != PROTOCOL
              for n, line in enumerate(prose_lines(path), start=1) if row_of_keys.match(line)]
    assert not others, f"a topic table outside docs/protocol.md: {others}"
