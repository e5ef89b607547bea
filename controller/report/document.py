"""A small document model both renderers read: headings, paragraphs, tables, code, figures."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path


@dataclass
class Heading:
    level: int
    text: str


@dataclass
class Para:
    text: str


@dataclass
class Bullets:
    items: list[str]


@dataclass
class Table:
    headers: list[str]
    rows: list[list[str]]


@dataclass
class Code:
    text: str


@dataclass
class Figure:
    path: Path
    caption: str


#: The marks of a verdict row: judged against a bound ("pass", "warn", "fail"), or "" (no bound).
MARKS = ("pass", "warn", "fail", "")


@dataclass
class VerdictRow:
    """One line of the verdict: what it is about, this run's figures, the bound it is judged against."""

    mark: str       # one of MARKS
    item: str
    value: str
    bound: str = ""


@dataclass
class Verdict:
    """The report's opening: the overall mark (the worst row's), a one-line headline, the rows."""

    overall: str
    headline: str
    rows: list[VerdictRow]


Block = Heading | Para | Bullets | Table | Code | Figure | Verdict


@dataclass
class Document:
    title: str
    blocks: list[Block] = field(default_factory=list)

    def add(self, *blocks: Block) -> None:
        self.blocks.extend(blocks)
