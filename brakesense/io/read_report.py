"""What a log reader kept and skipped: the report every reader fills (one per file)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path


@dataclass
class ReadReport:
    """What reading one file found: frames read, lines or records skipped, and whether it was
    damaged."""

    path: Path
    frames: int = 0
    skipped: int = 0
    comments: int = 0
    damaged: bool = False
    problems: list[str] = field(default_factory=list)

    def note(self, problem: str) -> None:
        if len(self.problems) < 20:  # printable: a binary file's bytes must not reach the terminal
            self.problems.append(problem.encode("ascii", "backslashreplace").decode("ascii")[:200])

    def summary(self) -> str:
        s = f"{self.path.name}: {self.frames} frames"
        if self.skipped:
            s += f", {self.skipped} unreadable line(s)/record(s) skipped"
        if self.damaged:
            s += " (file damaged: read up to the damage)"
        return s
