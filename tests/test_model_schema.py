"""The model file's schema (ctabs.app._modelschema) against its two other descriptions: the
key tables of docs/model-file.md, read here as Markdown, and the parser's own
"unknown key (allowed: ...)" messages."""

from __future__ import annotations

import copy
import re
import tomllib
from pathlib import Path
from typing import Any

import pytest
from ctabs.app import _modelschema as S
from ctabs.app.modelfile import parse_model
from ctabs.exceptions import ModelFileError

ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "model-file.md"

# The heading of docs/model-file.md that documents each table. Its section runs to the
# next heading of the same or a higher level, or to the next heading listed here.
HEADINGS: dict[type[S.Table], str] = {
    S.BoxTable: "Units and values",
    S.ModelTable: "`[model]`",
    S.OptionsTable: "`[options]`",
    S.TemplateTable: "`[subsystems.NAME]`",
    S.TemplateSpecTable: "`[subsystems.NAME.spec]`",
    S.NetworkTable: "`[network]`",
    S.MemberTable: "`network.members`",
    S.CouplingTable: "`network.coupling`",
    S.OverrideTable: "`[[network.override]]`",
    S.AbstractionTable: "`[abstraction]`",
    S.InputsTable: "`abstraction.inputs`",
    S.CertificateTable: "`[certificate]`",
    S.SpecTable: "`[spec]`",
    S.TransitionTable: "`spec.transitions`",
    S.SimulationTable: "`[simulation]`",
    S.PaperTable: "`[paper]`",
}


def _headings(lines: list[str]) -> list[tuple[int, int, str]]:
    """(line number, level, text) of every Markdown heading outside code blocks."""
    out, fenced = [], False
    for i, line in enumerate(lines):
        if line.startswith("```"):
            fenced = not fenced
        m = None if fenced else re.match(r"(#+) (.*)", line)
        if m:
            out.append((i, len(m.group(1)), m.group(2).strip()))
    return out


def _key_tables(lines: list[str]) -> list[tuple[int, list[str]]]:
    """(line number, keys) per row of every table whose first column is headed "key":
    the keys are the code spans of the row's first cell."""
    rows = []
    in_table = False
    for i, line in enumerate(lines):
        if re.match(r"\| key \|", line):
            in_table = True
            continue
        if in_table and line.startswith("|"):
            if re.match(r"\|[-| ]+\|$", line):
                continue
            first = line.split("|")[1]
            rows.append((i, re.findall(r"`([^`]+)`", first)))
        else:
            in_table = False
    return rows


def _documented() -> tuple[dict[type[S.Table], set[str]], list[tuple[int, list[str]]]]:
    """The keys each table's section documents, and the rows outside every section."""
    lines = DOC.read_text(encoding="utf-8").splitlines()
    heads = _headings(lines)
    texts = [h[2] for h in heads]
    spans: dict[type[S.Table], range] = {}
    for table, text in HEADINGS.items():
        assert texts.count(text) == 1, (table.__name__, text, "heading not found once")
        j = texts.index(text)
        start, level = heads[j][0], heads[j][1]
        end = len(lines)
        for i, lev, t in heads[j + 1 :]:
            if lev <= level or t in HEADINGS.values():
                end = i
                break
        spans[table] = range(start, end)
    keys: dict[type[S.Table], set[str]] = {t: set() for t in HEADINGS}
    orphans = []
    for i, ks in _key_tables(lines):
        owners = [t for t, r in spans.items() if i in r]
        if not owners:
            orphans.append((i + 1, ks))
        for t in owners:
            keys[t].update(ks)
    return keys, orphans


def _own_keys(table: type[S.Table]) -> set[str]:
    merged = set(table.MERGES.keys()) if table.MERGES is not None else set()
    return set(table.keys()) - merged


def test_every_table_is_documented() -> None:
    assert set(HEADINGS) | {S.Document} == set(S.TABLES)


@pytest.mark.parametrize("table", list(HEADINGS), ids=lambda t: t.__name__)
def test_doc_key_table_matches_the_schema(table: type[S.Table]) -> None:
    """The keys in the section's key tables are exactly the table's keys: none missing
    from the docs, none documented that the parser refuses."""
    keys, _ = _documented()
    for k in keys[table]:
        assert re.fullmatch(r"[A-Za-z_]\w*", k), (table.__name__, k, "not a bare key")
    assert keys[table] == _own_keys(table), table.__name__


def test_no_key_table_outside_a_section() -> None:
    _, orphans = _documented()
    assert not orphans, orphans


def test_top_level_sections_are_the_headings() -> None:
    """Every level-2 heading `[name]` / `[name.NAME]` is a top-level key and back."""
    lines = DOC.read_text(encoding="utf-8").splitlines()
    sections = set()
    for _, level, text in _headings(lines):
        m = re.fullmatch(r"`\[(\w+)(\.NAME)?\]`", text)
        if level == 2 and m:
            sections.add(m.group(1))
    assert sections == set(S.Document.keys())


def _allowed_by_parser(data: dict[str, Any], where: list[Any]) -> set[str]:
    doc = copy.deepcopy(data)
    table = doc
    for k in where:
        table = table.setdefault(k, {}) if isinstance(k, str) else table[k]
    table["zzz_not_a_key"] = 1
    with pytest.raises(ModelFileError, match="unknown key") as exc:
        parse_model(doc, "m.toml")
    dotted = ".".join(k if isinstance(k, str) else f"[{k}]" for k in where).replace(".[", "[")
    assert exc.value.key == (f"{dotted}." if dotted else "") + "zzz_not_a_key"
    listed = re.search(r"allowed: ([^)]*)\)$", str(exc.value))
    assert listed is not None, str(exc.value)
    return set(listed.group(1).split(", "))


def _example(name: str) -> dict[str, Any]:
    return tomllib.loads((ROOT / "examples" / name).read_text(encoding="utf-8"))


ROOMS_PLACES: list[tuple[list[Any], type[S.Table]]] = [
    ([], S.Document),
    (["model"], S.ModelTable),
    (["options"], S.OptionsTable),
    (["subsystems", "room"], S.TemplateTable),
    (["subsystems", "room", "spec"], S.TemplateSpecTable),
    (["subsystems", "room", "X"], S.BoxTable),
    (["network"], S.NetworkTable),
    (["network", "coupling"], S.CouplingTable),
    (["network", "members", 0], S.MemberTable),
    (["network", "override", 0], S.OverrideTable),
    (["abstraction"], S.AbstractionTable),
    (["abstraction", "inputs"], S.InputsTable),
    (["certificate"], S.CertificateTable),
    (["spec"], S.SpecTable),
    (["simulation"], S.SimulationTable),
    (["paper"], S.PaperTable),
]


@pytest.mark.parametrize("where,table", ROOMS_PLACES, ids=lambda x: getattr(x, "__name__", ""))
def test_parser_allows_exactly_the_schema(where: list[Any], table: type[S.Table]) -> None:
    """The parser's unknown-key message at each place lists the schema's keys."""
    data = _example("rooms100.toml")
    if where[:2] == ["network", "override"]:
        data["network"]["override"] = [{"index": 0}]
    assert _allowed_by_parser(data, where) == set(table.keys())


def test_parser_allows_exactly_the_transition_schema() -> None:
    data = _example("sequencing.toml")
    assert data["spec"]["kind"] == "automaton"
    assert _allowed_by_parser(data, ["spec", "transitions", 0]) == {"from", "guard", "to"}
    assert set(S.TransitionTable.keys()) == {"from", "guard", "to"}
