"""How long a long run has left: work counted in phases, each phase's rate measured as it goes.

``stackcause evaluate`` says up front how much work it will do and, once a phase
has done some of it, how long the rest will take at the rate measured so far
(work of a phase not yet started is priced at a measured rate of a phase that has
one, else left out and said so). Pure: the caller passes the clock's readings.
"""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass
class Phase:
    name: str
    total: int
    done: int = 0
    seconds: float = 0.0  # time spent on the done units

    @property
    def rate_s(self) -> float | None:
        """Seconds per unit, once a unit is done."""
        return self.seconds / self.done if self.done else None


@dataclass
class WorkEstimate:
    phases: dict[str, Phase] = field(default_factory=dict)
    current: str | None = None
    last_t: float | None = None

    def add(self, name: str, units: int) -> None:
        phase = self.phases.setdefault(name, Phase(name, 0))
        phase.total += max(0, int(units))

    def start(self, name: str, now: float) -> None:
        """Work on phase ``name`` begins at ``now``."""
        self.current = name
        self.last_t = now

    def advance(self, name: str, units: int, now: float) -> None:
        """``units`` more of phase ``name`` are done at ``now``: the time since the last reading was theirs."""
        phase = self.phases[name]
        if self.last_t is not None:
            phase.seconds += max(0.0, now - self.last_t)
        self.last_t = now
        self.current = name
        phase.done = min(phase.total, phase.done + units)

    def remaining_s(self) -> float | None:
        """Seconds left at the measured rates; None until some rate is known."""
        rates = [p.rate_s for p in self.phases.values() if p.rate_s is not None]
        if not rates:
            return None
        fallback = max(rates)
        return sum((p.total - p.done) * (p.rate_s if p.rate_s is not None else fallback) for p in self.phases.values())

    def summary(self) -> str:
        return ", ".join(f"{p.total} {p.name}" for p in self.phases.values() if p.total)


def format_duration(seconds: float) -> str:
    if seconds < 90:
        return f"{seconds:.0f} s"
    if seconds < 5400:
        return f"{seconds / 60:.0f} min"
    return f"{seconds / 3600:.1f} h"
