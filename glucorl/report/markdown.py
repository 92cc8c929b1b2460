"""The report as blocks (headings, paragraphs, tables, figures), rendered as markdown and as self-contained HTML."""

from __future__ import annotations

import base64
import html
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any


# ---------------------------------------------------------------------- report blocks
@dataclass
class Report:
    blocks: list[tuple[str, Any]] = field(default_factory=list)

    def h(self, level: int, text: str) -> None:
        self.blocks.append(("h", (level, text)))

    def p(self, text: str) -> None:
        self.blocks.append(("p", text))

    def table(self, head: list[str], rows: list[list[str]]) -> None:
        self.blocks.append(("table", (head, rows)))

    def figure(self, path: Path, caption: str) -> None:
        self.blocks.append(("figure", (path, caption)))

    def markdown(self, root: Path) -> str:
        out = []
        for kind, v in self.blocks:
            if kind == "h":
                out.append("#" * v[0] + " " + v[1])
            elif kind == "p":
                out.append(v)
            elif kind == "table":
                head, rows = v
                out.append(
                    "\n".join(
                        ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
                        + ["| " + " | ".join(r) + " |" for r in rows]
                    )
                )
            else:
                out.append(f"![{v[1]}]({v[0].relative_to(root).as_posix()})\n\n*{v[1]}*")
        return "\n\n".join(out) + "\n"

    def html(self, title: str) -> str:
        out = [
            f"<!doctype html><html><head><meta charset='utf-8'><title>{html.escape(title)}</title>"
            "<style>body{font-family:sans-serif;max-width:1200px;margin:2em auto;line-height:1.4}"
            "table{border-collapse:collapse;margin:1em 0;font-size:90%}"
            "td,th{border:1px solid #bbb;padding:3px 7px;text-align:right}"
            "td:first-child,th:first-child{text-align:left}img{max-width:100%}"
            "figcaption{font-style:italic;color:#444}</style></head><body>"
        ]
        for kind, v in self.blocks:
            if kind == "h":
                out.append(f"<h{v[0]}>{html.escape(v[1])}</h{v[0]}>")
            elif kind == "p":
                out.append("<p>" + re.sub(r"`([^`]+)`", r"<code>\1</code>", html.escape(v)) + "</p>")
            elif kind == "table":
                head, rows = v
                out.append(
                    "<table><tr>"
                    + "".join(f"<th>{html.escape(c)}</th>" for c in head)
                    + "</tr>"
                    + "".join(
                        "<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in r) + "</tr>" for r in rows
                    )
                    + "</table>"
                )
            else:
                data = base64.b64encode(Path(v[0]).read_bytes()).decode()
                out.append(
                    f"<figure><img alt='{html.escape(v[1])}' src='data:image/png;base64,{data}'>"
                    f"<figcaption>{html.escape(v[1])}</figcaption></figure>"
                )
        out.append("</body></html>")
        return "\n".join(out)
