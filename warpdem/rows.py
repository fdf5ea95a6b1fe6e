"""Sizes of the per-particle rows: the contact rows (history against particles and planes) and
the neighbour rows, and how they grow when a particle needs more columns than they hold.

Rows whose size the user left unset grow on overflow (``Simulation`` puts the last good state
back, widens them and runs the steps since again); a size the user set is kept, and an overflow
of it raises :class:`warpdem.CapacityError`. This module holds the arithmetic only.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

DEFAULT_CONTACT_COLUMNS = 8
"""Contact columns per particle for equal spheres (times the size factor for mixed sizes): a dense
packing of equal spheres holds about 6 contacts a sphere (12 at most, the kissing number), and
rows left at their default grow where a particle needs more."""
DEFAULT_SKIN_NEIGHBOR_COLUMNS = 8
"""``max_neighbors_per_particle`` with a skin, for equal spheres (times the size factor): the rows
then hold 8 + ``skin_margin(8)`` = 16 columns. Settled random piles of 5,880 equal spheres (skin
0.4 R_min, CUDA's full rows) had at most 13 (friction 0.3) and 14 (frictionless) neighbours, a
mean of 8.5 to 9.5; a face-centred crystal has 12 within a skin of 0.4 R. A larger skin scales
it by :func:`skin_volume_factor` (the trial transfer's rocks at 800 a second had 19 neighbours
with a skin of 1.2 R_min, 13 with 0.8 and 9 with 0.4). Rows left at their default grow where a
particle needs more."""
REFERENCE_SKIN = 0.4
"""Skin [R_min] that ``DEFAULT_SKIN_NEIGHBOR_COLUMNS`` is sized for; larger skins scale it by
:func:`skin_volume_factor`."""


def skin_volume_factor(skin_in_r_min: float) -> float:
    """How many more neighbours a skin of ``skin_in_r_min`` [R_min] finds than ``REFERENCE_SKIN``
    does, for equal spheres: the volume of the reach 2 R + skin against 2 R + 0.4 R, at least 1
    (0.8 R_min: 1.59; 1.2 R_min: 2.37)."""
    return max(1.0, ((2.0 + float(skin_in_r_min)) / (2.0 + REFERENCE_SKIN)) ** 3)


MAX_ROW_COLUMNS = 512
"""Largest row the defaults and the growth on overflow give (an explicit setting may be larger)."""
ROW_GROWTH = 1.5
"""A full row grows to at least this multiple of its size (fewer reruns when contacts keep adding)."""


def skin_margin(columns: int) -> int:
    """Extra neighbour columns that a skin's rows hold beyond ``columns`` (pairs within the skin)."""
    return max(8, columns // 2)


def _grown(columns: int, needed: int, fits) -> int | None:
    """The smallest size >= ROW_GROWTH x ``columns`` whose rows ``fits(size)`` hold ``needed``
    entries; None beyond MAX_ROW_COLUMNS."""
    size = max(columns + 1, math.ceil(ROW_GROWTH * columns))
    while not fits(size, needed):
        size += 1
    return size if size <= MAX_ROW_COLUMNS else (MAX_ROW_COLUMNS if fits(MAX_ROW_COLUMNS, needed) else None)


@dataclass(frozen=True)
class RowSizes:
    """Columns of a simulation's rows, and which of them may grow."""

    contacts: int
    """Columns of the contact rows (``max_contacts_per_particle``)."""
    neighbors: int
    """``max_neighbors_per_particle``; with a skin the neighbour rows hold ``skin_margin`` more."""
    skin: bool
    """The neighbour rows have a skin."""
    contacts_grow: bool
    """``max_contacts_per_particle`` was left unset."""
    neighbors_grow: bool
    """The setting that sizes the neighbour rows was left unset."""
    neighbors_follow: bool
    """No skin and ``max_neighbors_per_particle`` unset: the neighbour rows are as wide as the contact
    rows (the neighbours are the contacts)."""

    @property
    def neighbor_rows(self) -> int:
        """Columns of the neighbour rows."""
        return self.neighbors + (skin_margin(self.neighbors) if self.skin else 0)

    def grown(self, contacts_needed: int, neighbors_needed: int) -> RowSizes | None:
        """Sizes that hold a particle's ``contacts_needed`` contacts (particles and planes) and
        ``neighbors_needed`` neighbours (0: that row did not overflow), each grown row at least
        ROW_GROWTH times wider; None where a full row may not grow (its size was set, or it would
        pass MAX_ROW_COLUMNS)."""
        contacts, neighbors = self.contacts, self.neighbors
        if contacts_needed > contacts:
            if not self.contacts_grow:
                return None
            contacts = _grown(self.contacts, contacts_needed, lambda size, need: size >= need)
            if contacts is None:
                return None
        if neighbors_needed > self.neighbor_rows:
            if not self.neighbors_grow:
                return None
            if self.neighbors_follow:
                wider = _grown(self.contacts, neighbors_needed, lambda size, need: size >= need)
                if wider is None:
                    return None
                contacts = max(contacts, wider)
            else:
                margin = skin_margin if self.skin else (lambda size: 0)
                neighbors = _grown(self.neighbors, neighbors_needed, lambda size, need: size + margin(size) >= need)
                if neighbors is None:
                    return None
        if self.neighbors_follow:
            neighbors = contacts
        elif self.neighbors_grow:
            neighbors = max(neighbors, contacts)  # contacts are found among the neighbours
        return dataclasses.replace(self, contacts=contacts, neighbors=neighbors)

    def holding(self, contacts: int) -> RowSizes | None:
        """Sizes whose contact rows hold ``contacts`` columns (a checkpoint's rows), or None where
        they are narrower and may not grow; the neighbour rows keep up with them as on overflow."""
        if contacts <= self.contacts:
            return self
        if not self.contacts_grow:
            return None
        neighbors = contacts if self.neighbors_follow else (
            max(self.neighbors, contacts) if self.neighbors_grow else self.neighbors)
        return dataclasses.replace(self, contacts=contacts, neighbors=neighbors)
