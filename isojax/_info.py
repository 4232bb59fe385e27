"""The shared part of the samplers' info tuples: fractions of the proposals."""

from __future__ import annotations

__all__ = ["Fractions"]


class Fractions:
    """Mixin for NamedTuple infos with ``proposals``, ``out_of_cell``, ``rejected``
    and ``accepted`` fields (the paper's Table 1 columns as fractions)."""

    __slots__ = ()

    def _fraction(self, count) -> float:
        return count / max(self.proposals, 1)

    @property
    def acceptance(self) -> float:
        return self._fraction(self.accepted)

    @property
    def out_of_cell_fraction(self) -> float:
        return self._fraction(self.out_of_cell)

    @property
    def rejected_fraction(self) -> float:
        return self._fraction(self.rejected)

    @property
    def accepted_fraction(self) -> float:
        return self._fraction(self.accepted)
