"""Command-line helpers shared by gleam-node, gleam-host and gleam-demo."""

from __future__ import annotations

import argparse
import re


def join_flag_values(argv: list[str], flags: tuple[str, ...]) -> list[str]:
    """``argv`` with ``FLAG -VALUE`` written ``FLAG=-VALUE`` for ``flags`` when VALUE starts with a
    digit after the dash (never an option), so the flag's own check says what is wrong with it
    (argparse alone says "expected one argument" for ``--bandwidth -5kB/s``)."""
    out: list[str] = []
    i = 0
    while i < len(argv):
        if argv[i] in flags and i + 1 < len(argv) and re.match(r"-\.?\d", argv[i + 1]):
            out.append(f"{argv[i]}={argv[i + 1]}")
            i += 2
            continue
        out.append(argv[i])
        i += 1
    return out


def bracket_arg(text: str) -> int | str:
    """``--bracket``'s value: ``auto`` or a number of frames."""
    if text.strip().lower() == "auto":
        return "auto"
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is neither a number of frames nor auto") from None
