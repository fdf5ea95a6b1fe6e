"""Particle factories (insertion at a rate), size distributions, and removal (domain box, sinks).

Insertion runs on the host between chunks of substeps: once per factory ``interval``, the
simulation stops stepping, finds the free slots and the live particles near the factory's region
on the device and reads back only those (:class:`FreeSlots`, ``FactoryRunner._near_particles``:
the cost on the host grows with what is inserted and what is near, not with the slot count),
places the particles due by then at random non-overlapping spots in the region (bounded
attempts, seeded generator), and writes them to free slots with one kernel launch. The substeps
between insertions stay free of host synchronisation (and can be captured in a CUDA graph).
Removal runs on the device every step (:mod:`warpdem.kernels.insertion`).

Rates are tracked as a running target: at each insertion time t the factory has inserted
``rate * (t - start)`` particles (or kilograms: particles are added while the delivered mass stays
within half a particle of the target), so the delivered rate is exact to one particle.

Clump factories (``template=``): the scene reserves ``capacity`` inactive clumps, each with its
sphere slots, parked like free slots (the clump integrator skips inactive clumps, their spheres
are inactive). An insertion fills a reserved clump: the template scaled by the drawn size over
its largest sphere radius, turned by a uniformly random quaternion from the factory's generator,
placed where its bounding sphere overlaps no live sphere. Rates count clumps and clump masses.
Removal takes a clump whole when its centre of mass leaves the domain or enters a sink
(:func:`warpdem.kernels.insertion.remove_bodies`) and frees its slot for the same factory.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import numpy as np
import warp as wp

from . import _validate as check
from .kernels.insertion import compact_flagged_slots, flag_free_slots, gather_near_particles
from .materials import solid_sphere_mass

TONNE_PER_HOUR = 1000.0 / 3600.0
"""1 t/h in kg/s."""


# -- size distributions ------------------------------------------------------------------------
class SizeDistribution:
    """Particle radii [m] drawn by number."""

    def sample(self, rng: np.random.Generator, count: int) -> np.ndarray:
        raise NotImplementedError

    def bounds(self) -> tuple[float, float]:
        """Smallest and largest radius [m] it can draw."""
        raise NotImplementedError

    def mean_cube(self) -> float:
        """E[r^3] [m^3] by number (mass per particle = 4/3 pi rho E[r^3])."""
        raise NotImplementedError


@dataclass
class Fixed(SizeDistribution):
    """Every particle has ``radius`` [m]."""

    radius: float

    def __post_init__(self):
        self.radius = check.positive("Fixed.radius", self.radius, "m")

    def sample(self, rng, count):
        return np.full(count, self.radius)

    def bounds(self):
        return self.radius, self.radius

    def mean_cube(self):
        return self.radius**3


@dataclass
class Uniform(SizeDistribution):
    """Radius uniform in [low, high] [m] (by number)."""

    low: float
    high: float

    def __post_init__(self):
        self.low = check.positive("Uniform.low", self.low, "m")
        self.high = check.positive("Uniform.high", self.high, "m")
        if self.high < self.low:
            raise ValueError(f"Uniform.high must be >= Uniform.low, got {self.high} < {self.low}")

    def sample(self, rng, count):
        return rng.uniform(self.low, self.high, count)

    def bounds(self):
        return self.low, self.high

    def mean_cube(self):
        a, b = self.low, self.high
        return (b**4 - a**4) / (4.0 * (b - a)) if b > a else a**3

    def cdf(self, r):
        return np.clip((np.asarray(r) - self.low) / max(self.high - self.low, 1e-300), 0.0, 1.0)


@dataclass
class Normal(SizeDistribution):
    """Normal radius (mean, std [m]) truncated to [low, high] (default mean -/+ 3 std; low > 0).

    Draws outside the caps are redrawn, so the result follows the truncated normal law.
    """

    mean: float
    std: float
    low: float | None = None
    high: float | None = None

    def __post_init__(self):
        self.mean = check.positive("Normal.mean", self.mean, "m")
        self.std = check.positive("Normal.std", self.std, "m")
        if self.low is None:
            if self.mean - 3.0 * self.std <= 0.0:
                raise ValueError(f"Normal.low must be given (> 0 [m]): mean - 3 std = {self.mean - 3 * self.std:g} <= 0")
            self.low = self.mean - 3.0 * self.std
        self.low = check.positive("Normal.low", self.low, "m")
        self.high = check.positive("Normal.high", self.mean + 3.0 * self.std if self.high is None else self.high, "m")
        if self.high <= self.low:
            raise ValueError(f"Normal.high must exceed Normal.low, got {self.high} <= {self.low}")

    def sample(self, rng, count):
        out = np.empty(0)
        while len(out) < count:
            draw = rng.normal(self.mean, self.std, max(2 * (count - len(out)), 16))
            out = np.concatenate([out, draw[(draw >= self.low) & (draw <= self.high)]])
        return out[:count]

    def bounds(self):
        return self.low, self.high

    def _grid(self):
        r = np.linspace(self.low, self.high, 4001)
        pdf = np.exp(-0.5 * ((r - self.mean) / self.std) ** 2)
        return r, pdf / np.trapezoid(pdf, r)

    def mean_cube(self):
        r, pdf = self._grid()
        return float(np.trapezoid(pdf * r**3, r))

    def cdf(self, r):
        from math import erf, sqrt

        def phi(z):
            return 0.5 * (1.0 + erf(z / sqrt(2.0)))

        lo, hi = phi((self.low - self.mean) / self.std), phi((self.high - self.mean) / self.std)
        z = (np.clip(np.asarray(r, dtype=float), self.low, self.high) - self.mean) / self.std
        return (np.vectorize(phi)(z) - lo) / (hi - lo)


@dataclass
class Discrete(SizeDistribution):
    """Radii [m] in given proportions, ``by="number"`` (fractions of the particle count) or
    ``by="mass"`` (fractions of the mass, as a sieve analysis gives them)."""

    radii: list
    fractions: list
    by: str = "number"

    def __post_init__(self):
        r = np.asarray(self.radii, dtype=np.float64).reshape(-1)
        f = np.asarray(self.fractions, dtype=np.float64).reshape(-1)
        if len(r) == 0 or len(r) != len(f):
            raise ValueError(f"Discrete.radii and Discrete.fractions must be non-empty and of equal length, "
                             f"got {len(r)} and {len(f)}")
        if not np.all(np.isfinite(r) & (r > 0)):
            raise ValueError(f"Discrete.radii must all be > 0 [m], got {r.tolist()}")
        if not np.all(np.isfinite(f) & (f >= 0)) or f.sum() <= 0:
            raise ValueError(f"Discrete.fractions must be >= 0 with a positive sum, got {f.tolist()}")
        if self.by not in ("number", "mass"):
            raise ValueError(f"Discrete.by must be 'number' or 'mass', got {self.by!r}")
        self.radii = r
        self.fractions = f / f.sum()
        # number fractions: by mass, n_k ~ w_k / r_k^3
        n = self.fractions if self.by == "number" else self.fractions / r**3
        self.number_fractions = n / n.sum()

    def sample(self, rng, count):
        return self.radii[rng.choice(len(self.radii), size=count, p=self.number_fractions)]

    def bounds(self):
        return float(self.radii.min()), float(self.radii.max())

    def mean_cube(self):
        return float(np.sum(self.number_fractions * self.radii**3))


# -- regions -----------------------------------------------------------------------------------
@dataclass
class Region:
    """An oriented box: centre [m], three unit axes (rows), half extents [m] along them."""

    center: np.ndarray
    axes: np.ndarray
    half_extents: np.ndarray

    @classmethod
    def box(cls, lower, upper) -> "Region":
        """The axis-aligned box lower..upper [m]."""
        lo = check.vector3("Region.box.lower", lower)
        hi = check.vector3("Region.box.upper", upper)
        if np.any(hi <= lo):
            raise ValueError(f"Region.box.upper must exceed lower on every axis, got {lo.tolist()} and {hi.tolist()}")
        return cls(0.5 * (lo + hi), np.eye(3), 0.5 * (hi - lo))

    def sample_centers(self, rng: np.random.Generator, radii: np.ndarray) -> np.ndarray:
        """Uniform points where spheres of ``radii`` lie wholly inside the region."""
        room = self.half_extents[None, :] - radii[:, None]
        local = rng.uniform(-1.0, 1.0, (len(radii), 3)) * room
        return self.center + local @ self.axes

    @property
    def bounding_radius(self) -> float:
        return float(np.linalg.norm(self.half_extents))

    def volume(self) -> float:
        return float(8.0 * np.prod(self.half_extents))


# -- factories ---------------------------------------------------------------------------------
@dataclass
class Factory:
    """Inserts particles into ``region`` at a rate (see :meth:`warpdem.Scene.add_factory`)."""

    name: str
    region: Region
    material: int
    sizes: SizeDistribution
    particles_per_second: float | None
    kg_per_second: float | None
    velocity: np.ndarray
    angular_velocity: np.ndarray
    start: float
    stop: float | None
    interval: float
    max_attempts: int
    seed: int
    capacity: int
    density: float
    template: object = None
    """A :class:`warpdem.ClumpTemplate` when the factory emits clumps (None: spheres)."""
    # running totals
    inserted: int = 0
    inserted_mass: float = 0.0
    """Delivered so far [kg]."""
    shortfall: int = 0
    """Particles due but not placed at the last insertion (region full or capacity exhausted)."""
    events: int = 0
    _rng: np.random.Generator | None = None
    _pending: float | None = None
    _warned: bool = False
    _clump: dict | None = None
    """Body frame of the template (mass, principal moments, offsets, radii at the reference size)."""
    _body_slots: np.ndarray | None = None
    """Clump (body) indices reserved for this factory (set when the scene is finalized)."""
    _body_first: np.ndarray | None = None
    """First sphere slot of each reserved clump."""

    @property
    def mean_particle_mass(self) -> float:
        """[kg], by number (a clump counts as one particle of its mass)."""
        if self._clump is not None:
            return self._clump["mass"] * self.sizes.mean_cube() / self._clump["reference_radius"] ** 3
        return 4.0 / 3.0 * math.pi * self.density * self.sizes.mean_cube()

    def particle_mass(self, size: float) -> float:
        """Mass [kg] of one particle of the drawn ``size`` (a sphere's radius, or the radius of a
        clump's largest sphere: the template scaled by size / its largest radius)."""
        if self._clump is not None:
            return self._clump["mass"] * (size / self._clump["reference_radius"]) ** 3
        return 4.0 / 3.0 * math.pi * self.density * size**3

    def extent(self, size: float) -> float:
        """Bounding radius [m] of a particle of the drawn ``size`` (placement keeps it clear)."""
        if self._clump is not None:
            return self._clump["bounding_radius"] * size / self._clump["reference_radius"]
        return float(size)

    @property
    def rate(self) -> float:
        """Particles per second asked (derived from kg/s by the mean particle mass)."""
        if self.particles_per_second is not None:
            return self.particles_per_second
        return self.kg_per_second / self.mean_particle_mass

    def next_time(self) -> float:
        return self.start + self.events * self.interval

    def finished(self) -> bool:
        return self.stop is not None and self.next_time() > self.stop + 1e-12

    def report(self) -> dict:
        """Inserted count and mass [kg], asked totals to date, and the shortfall."""
        elapsed = max(0.0, min((self.events - 1) * self.interval, (self.stop - self.start) if self.stop is not None
                               else math.inf))
        return {"inserted": self.inserted, "inserted_mass": self.inserted_mass,
                "asked": self.rate * elapsed,
                "asked_mass": (self.kg_per_second if self.kg_per_second is not None
                               else self.rate * self.mean_particle_mass) * elapsed,
                "shortfall": self.shortfall}

    # which radii are due at the event ending at ``until`` [s] of simulated time
    def _due(self, until: float) -> list[float]:
        rng = self._rng
        if self.particles_per_second is not None:
            target = int(math.floor(self.particles_per_second * (until - self.start) + 0.5))
            return list(self.sizes.sample(rng, max(0, target - self.inserted)))
        target = self.kg_per_second * (until - self.start)
        radii, mass = [], self.inserted_mass
        while True:
            if self._pending is None:
                self._pending = float(self.sizes.sample(rng, 1)[0])
            m = self.particle_mass(self._pending)
            if mass + 0.5 * m > target:
                break
            radii.append(self._pending)
            mass += m
            self._pending = None
        return radii


def clump_body(template, density: float) -> dict:
    """The body frame of a clump template for a factory: mass [kg], principal moments [kg m^2],
    principal axes as a quaternion (body -> template frame), sphere offsets in the body frame [m],
    radii [m], the largest radius (the reference size) and the bounding radius about the centre of mass."""
    from .clumps import quaternion_from_matrix

    mass, moments, axes, offsets = template.body_frame(density)
    radii = np.asarray(template.radii, dtype=np.float64)
    return {"mass": float(mass), "moments": np.asarray(moments, dtype=np.float64), "axes": quaternion_from_matrix(axes),
            "offsets": np.asarray(offsets, dtype=np.float64), "radii": radii,
            "reference_radius": float(radii.max()),
            "bounding_radius": float(np.max(np.linalg.norm(offsets, axis=1) + radii))}


def make_factory(name, region, material_index, density, sizes, *, particles_per_second, kg_per_second,
                 tonnes_per_hour, velocity, angular_velocity, start, stop, interval, max_attempts, seed,
                 capacity, template=None) -> Factory:
    """Validate add_factory's arguments (see :meth:`warpdem.Scene.add_factory`)."""
    if not isinstance(region, Region):
        raise ValueError(f"add_factory.region must be a warpdem.Region (Region.box(...) or a conveyor's "
                         f"feed_region(...)), got {type(region).__name__}")
    clump = None
    if template is not None:
        from .clumps import ClumpTemplate

        if not isinstance(template, ClumpTemplate):
            raise ValueError(f"add_factory.template must be a warpdem.ClumpTemplate (e.g. warpdem.shapes.rock3(r)) "
                             f"or None, got {type(template).__name__}")
        clump = clump_body(template, density)
        if sizes is None:  # every clump is the template as given
            sizes = Fixed(clump["reference_radius"])
    elif sizes is None:
        raise ValueError("add_factory.sizes must be a size distribution (Fixed, Uniform, Normal, Discrete); "
                         "it may be None only with a template")
    if not isinstance(sizes, SizeDistribution):
        raise ValueError(f"add_factory.sizes must be a size distribution (Fixed, Uniform, Normal, Discrete), "
                         f"got {type(sizes).__name__}")
    given = [x is not None for x in (particles_per_second, kg_per_second, tonnes_per_hour)]
    if sum(given) != 1:
        raise ValueError("add_factory needs exactly one of particles_per_second, kg_per_second or tonnes_per_hour")
    if particles_per_second is not None:
        particles_per_second = check.positive("add_factory.particles_per_second", particles_per_second, "1/s")
    if kg_per_second is not None:
        kg_per_second = check.positive("add_factory.kg_per_second", kg_per_second, "kg/s")
    if tonnes_per_hour is not None:
        kg_per_second = check.positive("add_factory.tonnes_per_hour", tonnes_per_hour, "t/h") * TONNE_PER_HOUR
    start = check.non_negative("add_factory.start", start, "s")
    if stop is not None:
        stop = check.positive("add_factory.stop", stop, "s")
        if stop <= start:
            raise ValueError(f"add_factory.stop must exceed start, got {stop} <= {start}")
    interval = check.positive("add_factory.interval", interval, "s")
    max_attempts = check.positive_int("add_factory.max_attempts", max_attempts)
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"add_factory.seed must be an integer >= 0, got {seed!r}")
    r_lo, r_hi = sizes.bounds()
    r_hi_extent = r_hi if clump is None else clump["bounding_radius"] * r_hi / clump["reference_radius"]
    if np.any(region.half_extents <= r_hi_extent):
        what = "radius" if clump is None else "bounding radius of the largest clump"
        raise ValueError(f"add_factory.region is too small for the largest particle: half extents "
                         f"{region.half_extents.tolist()} m must exceed the {what} {r_hi_extent:g} m")
    factory = Factory(
        name=name, region=region, material=material_index, sizes=sizes,
        particles_per_second=particles_per_second, kg_per_second=kg_per_second,
        velocity=check.vector3("add_factory.velocity", velocity),
        angular_velocity=check.vector3("add_factory.angular_velocity", angular_velocity),
        start=start, stop=stop, interval=interval, max_attempts=max_attempts, seed=int(seed), capacity=0,
        density=density, template=template, _clump=clump)
    if capacity is None:
        if stop is None:
            raise ValueError("add_factory needs stop [s] or capacity (the most particles it holds at once)")
        capacity = int(math.ceil(factory.rate * (stop - start) * 1.1)) + 16
    factory.capacity = check.positive_int("add_factory.capacity", capacity)
    factory._rng = np.random.default_rng(factory.seed)
    return factory


@dataclass
class Removal:
    """Domain box and sink boxes on the device, with the count, mass [kg] and mechanical energy [J]
    removed in each bin (bin 0: left the domain; bin k + 1: sink k). The removal kernels book each
    particle's kinetic + gravitational energy as it goes (:meth:`energy_terms`, for the ledger)."""

    domain_lower: wp.vec3
    domain_upper: wp.vec3
    sink_lower: wp.array
    sink_upper: wp.array
    names: list[str]
    removed_count: wp.array
    removed_mass: wp.array
    removed_energy: wp.array
    park_spacing: float = 1.0

    def energy_terms(self) -> dict[str, float]:
        """{"removed": kinetic + gravitational energy [J] of every particle removed so far}."""
        return {"removed": float(self.removed_energy.numpy().sum())}

    def totals(self) -> dict[str, tuple[int, float]]:
        """{bin name: (particles removed, mass removed [kg])}."""
        counts = self.removed_count.numpy()
        masses = self.removed_mass.numpy()
        return {name: (int(counts[k]), float(masses[k])) for k, name in enumerate(self.names)}


@dataclass
class SinkSpec:
    name: str
    lower: np.ndarray
    upper: np.ndarray


class FreeSlots:
    """Free slots in ascending order, found on the device and read back as they are taken.

    ``pop()`` gives the next lowest free slot; ``bool(slots)`` says whether any is left. The
    flags and their scan run once (on the first use), on the device; the host reads the total
    with the first batch of slots (one transfer), and then only the slots it takes, in batches.
    ``scratch`` (a :class:`SlotScratch`) lends the device arrays; without it they are allocated.
    """

    BATCH = 256

    def __init__(self, active: wp.array, sphere_body: wp.array, slots: wp.array, scratch: SlotScratch | None = None):
        """Slots are ``slots[k]`` (or every index of ``active`` if ``slots`` is empty) where
        ``active`` is 0 and, with ``sphere_body`` not empty, ``sphere_body`` is negative."""
        self._active, self._sphere_body, self._slots = active, sphere_body, slots
        self._scratch = scratch
        self._compact = None
        self._total = 0
        self._taken = 0
        self._batch = np.zeros(0, dtype=np.int64)

    def _find(self):
        device = self._active.device
        n = self._slots.shape[0] if self._slots.shape[0] > 0 else self._active.shape[0]
        scratch = self._scratch if self._scratch is not None else SlotScratch(device)
        flags, ranks, self._compact = scratch.arrays(n)
        if n == 0:
            self._total = 0
            return
        wp.launch(flag_free_slots, dim=n, device=device, inputs=[self._slots, self._active, self._sphere_body, flags])
        wp.utils.array_scan(flags, ranks, inclusive=False)
        wp.launch(compact_flagged_slots, dim=n, device=device, inputs=[self._slots, flags, ranks, self._compact])
        head = self._compact[:1 + min(self.BATCH, n)].numpy().astype(np.int64)  # the count and the first batch
        self._total = int(head[0])
        self._batch = head[1:1 + min(self.BATCH, self._total)]

    def __bool__(self) -> bool:
        if self._compact is None:
            self._find()
        return self._taken < self._total

    def pop(self) -> int:
        if not self:
            raise IndexError("no free slot left")
        start = self._taken - (self._taken % self.BATCH)
        if self._taken % self.BATCH == 0 and start > 0:
            self._batch = self._compact[1 + start:1 + min(start + self.BATCH, self._total)].numpy().astype(np.int64)
        slot = int(self._batch[self._taken - start])
        self._taken += 1
        return slot


class SlotScratch:
    """Device arrays that :class:`FreeSlots` searches reuse (flags, their scan, the compacted
    list with its count in front), grown to the largest slot count asked for."""

    def __init__(self, device):
        self.device = device
        self._size = -1
        self._arrays = None

    def arrays(self, n: int) -> tuple[wp.array, wp.array, wp.array]:
        """(flags, ranks, compacted) for ``n`` slots: views of length n, n and n + 1."""
        if n > self._size:
            self._size = n
            self._arrays = (wp.empty(n, dtype=wp.int32, device=self.device),
                            wp.empty(n, dtype=wp.int32, device=self.device),
                            wp.empty(n + 1, dtype=wp.int32, device=self.device))
        flags, ranks, compact = self._arrays
        return flags[:n], ranks[:n], compact[:n + 1]


class FactoryRunner:
    """Host side of the factories of one simulation: decides when to insert and where."""

    def __init__(self, simulation, factories: list[Factory]):
        self.simulation = simulation
        self.factories = factories
        m = simulation.model
        self._no_slots = wp.zeros(0, dtype=wp.int32, device=m.device)
        self._reserved: dict[int, wp.array] = {}
        self._near_count = wp.zeros(1, dtype=wp.int32, device=m.device)
        self._near = None  # (x, y, z, r) of the particles near a region, one per slot at most
        self._slot_scratch = SlotScratch(m.device)
        self.inserted_energy = 0.0
        """Kinetic + gravitational energy [J] of every particle inserted so far, booked as each is
        written (float64, from the values the device holds): see :meth:`energy_terms`."""

    def _reserved_bodies(self, f: Factory) -> wp.array:
        """The clump slots reserved for factory ``f``, on the device (int32)."""
        key = id(f)
        if key not in self._reserved:
            self._reserved[key] = wp.array(np.asarray(f._body_slots, dtype=np.int32), dtype=wp.int32,
                                           device=self.simulation.model.device)
        return self._reserved[key]

    def _near_particles(self, center: np.ndarray, reach: float) -> tuple[np.ndarray, np.ndarray]:
        """Centres [m] (k, 3) and radii [m] (k,) of the live particles with |x - center| < reach + r,
        gathered on the device (only these k cross to the host, in one read after their count),
        exact test in float64 here."""
        sim = self.simulation
        m = sim.model
        n = m.particle_count
        if self._near is None or self._near.shape[0] != n:
            self._near = wp.empty(n, dtype=wp.vec4, device=m.device)
        self._near_count.zero_()
        wp.launch(gather_near_particles, dim=n, device=m.device, inputs=[
            sim.state.positions, m.particle_radius, m.particle_active, wp.vec3(*np.asarray(center, dtype=np.float32)),
            float(reach), self._near_count, self._near])
        k = int(self._near_count.numpy()[0])
        if k == 0:
            return np.zeros((0, 3)), np.zeros(0)
        near = self._near[:k].numpy().astype(np.float64)
        x_near, r_near = near[:, :3], near[:, 3]
        keep = np.linalg.norm(x_near - center, axis=1) < reach + r_near
        return x_near[keep], r_near[keep]

    def energy_terms(self) -> dict[str, float]:
        """{"inserted": kinetic + gravitational energy [J] of the particles inserted so far}, for the
        energy ledger (each particle booked once, at the values it was written with)."""
        return {"inserted": self.inserted_energy}

    def _book(self, mass, inertia_energy, v, x) -> None:
        """Add 1/2 m |v|^2 + the rotational ``inertia_energy`` [J] - m g . x of new particles."""
        g = np.asarray(self.simulation.model.gravity, dtype=np.float64)
        v = np.asarray(v, dtype=np.float64).reshape(-1, 3)
        x = np.asarray(x, dtype=np.float64).reshape(-1, 3)
        mass = np.asarray(mass, dtype=np.float64)
        self.inserted_energy += float(np.sum(0.5 * mass * np.sum(v * v, axis=1) + inertia_energy - mass * (x @ g)))

    def next_time(self) -> float:
        times = [f.next_time() for f in self.factories if not f.finished()]
        return min(times) if times else math.inf

    def insert_due(self, now: float):
        """Run every insertion event due at simulated time ``now`` [s].

        Reads from the device only what the events need: the free slots they fill (found and
        compacted on the device, lowest index first) and the live particles near each region.
        """
        # an event is due when the clock is within half a step of it (whole steps rarely hit it exactly)
        slack = 0.5 * self.simulation.dt
        due = [f for f in self.factories if not f.finished() and f.next_time() <= now + slack]
        if not due:
            return
        sim = self.simulation
        m = sim.model
        bodies = m.bodies
        # free sphere slots (clump factories keep their own reserved clumps and their spheres)
        sphere_body = bodies.sphere_body if bodies is not None else self._no_slots
        free = FreeSlots(m.particle_active, sphere_body, self._no_slots, self._slot_scratch)
        new_slots, new_x, new_v, new_w, new_r, new_mat = [], [], [], [], [], []
        clumps = []  # (factory, body, centre, orientation quaternion (x, y, z, w) of the template, size)
        for f in due:
            free_bodies = None
            if f._clump is not None:
                free_bodies = FreeSlots(bodies.active, self._no_slots, self._reserved_bodies(f))
            while not f.finished() and f.next_time() <= now + slack:
                until = f.next_time()  # what fell due by this insertion time
                if f.stop is not None:
                    until = min(until, f.stop)
                radii = f._due(until)
                f.events += 1
                region = f.region
                reach = f.extent(f.sizes.bounds()[1])
                near_x, near_r = self._near_particles(region.center, region.bounding_radius + 2.0 * reach)
                others_x = [near_x]
                others_r = [near_r]
                placed = 0
                rng = f._rng
                slots_left = free if f._clump is None else free_bodies
                for r in radii:
                    if not slots_left:
                        break
                    extent = f.extent(r)  # clumps: kept clear by their bounding sphere
                    ox = np.concatenate(others_x) if others_x else np.zeros((0, 3))
                    orad = np.concatenate(others_r) if others_r else np.zeros(0)
                    spot = None
                    for _ in range(f.max_attempts):
                        x = region.sample_centers(rng, np.array([extent]))[0]
                        if len(ox) == 0 or np.all(np.linalg.norm(ox - x, axis=1) >= orad + extent):
                            spot = x
                            break
                    if spot is None:
                        break
                    slot = int(slots_left.pop())
                    others_x.append(spot[None, :])
                    others_r.append(np.array([extent]))
                    if f._clump is None:
                        new_slots.append(slot)
                        new_x.append(spot)
                        new_v.append(f.velocity)
                        new_w.append(f.angular_velocity)
                        new_r.append(r)
                        new_mat.append(f.material)
                    else:
                        from .clumps import random_orientations

                        clumps.append((f, slot, spot, random_orientations(1, rng)[0], r))
                    f.inserted += 1
                    f.inserted_mass += f.particle_mass(r)
                    placed += 1
                # what was asked and not placed stays due (the running target carries it)
                f.shortfall = len(radii) - placed
                if f.kg_per_second is not None and f.shortfall:
                    f._pending = float(radii[placed])
                if f.shortfall and not f._warned:
                    slot_kind = "particle" if f._clump is None else "clump"
                    why = (f"no free {slot_kind} slots: pass a larger capacity to add_factory" if not slots_left else
                           f"no free spot found in {f.max_attempts} attempts: enlarge the region or lower the rate")
                    warnings.warn(f"factory {f.name!r} placed {placed} of {len(radii)} particles due by "
                                  f"t = {until:.4g} s ({f.rate:.4g} particles/s asked): {why}", stacklevel=3)
                    f._warned = True
        if new_slots:
            self._insert_spheres(new_slots, new_x, new_v, new_w, new_r, new_mat)
        if clumps:
            self._insert_clumps(clumps)

    def _number(self, slots) -> None:
        """Give the particles now in ``slots`` the next persistent ids (one past the largest so far)."""
        ids = self.simulation.model.host["particle_id"]
        ids[np.asarray(slots, dtype=np.int64)] = int(ids.max()) + 1 + np.arange(len(slots))

    def _insert_spheres(self, new_slots, new_x, new_v, new_w, new_r, new_mat):
        from .kernels.insertion import insert_particles

        sim = self.simulation
        m = sim.model
        device = m.device

        slots = np.array(new_slots, dtype=np.int32)
        r_arr = np.array(new_r)
        mats = np.array(new_mat, dtype=np.int32)
        x64 = np.asarray(new_x, dtype=np.float64).reshape(-1, 3)
        # m, I and their inverses in float64 from the sampled radius, then rounded, as the scene
        # computes a placed sphere's: a slot filled here holds the values a placed sphere of that
        # radius and material holds, to the bit
        mass, inertia = solid_sphere_mass(r_arr, np.array([mat.density for mat in m.materials])[mats])
        values = np.empty((len(slots), 16), dtype=np.float32)  # one upload: see insert_particles
        values[:, 0:3] = x64
        values[:, 3:6] = x64 - values[:, 0:3]
        values[:, 6:9] = np.asarray(new_v, dtype=np.float32).reshape(-1, 3)
        values[:, 9:12] = np.asarray(new_w, dtype=np.float32).reshape(-1, 3)
        values[:, 12] = r_arr
        values[:, 13] = mass
        values[:, 14] = 1.0 / mass
        values[:, 15] = 1.0 / inertia
        wp.launch(insert_particles, dim=len(slots), device=device, inputs=[
            wp.array(np.stack([slots, mats], axis=1), dtype=wp.int32, device=device),
            wp.array(values, dtype=float, device=device),
            sim.state.positions, sim.state.position_residuals, sim.state.velocities, sim.state.angular_velocities, sim.state.orientations,
            sim.state.forces, sim.state.torques, m.particle_radius, m.particle_mass, m.particle_inv_mass,
            m.particle_inv_inertia, m.particle_material, m.particle_active, sim.contacts_history.count])
        if sim.solver.search.cover_slot(int(slots.max())):
            sim._graphs.clear()  # captured over fewer slots
        # host copies (energy reports read them), float64 as the scene's
        m.host["radius"][slots] = r_arr
        m.host["mass"][slots] = mass
        m.host["inertia"][slots] = inertia
        m.host["material"][slots] = mats
        spin = values[:, 9:12].astype(np.float64)
        self._book(mass, 0.5 * m.host["inertia"][slots] * np.sum(spin * spin, axis=1), values[:, 6:9], x64)
        self._number(slots)

    def _insert_clumps(self, clumps):
        """Fill reserved clump slots: the template scaled by size / its largest radius, turned by the
        drawn orientation, at the drawn centre of mass, with the factory's velocity and spin."""
        from .clumps import quaternion_multiply, rotation_matrix
        from .kernels.insertion import insert_bodies, insert_clump_spheres

        sim = self.simulation
        m = sim.model
        bodies, bs = m.bodies, sim.state.bodies
        device = m.device
        b_slot, b_x, b_v, b_l, b_w, b_q, b_m, b_i, b_rot = [], [], [], [], [], [], [], [], []
        s_slot, s_x, s_v, s_w, s_q, s_off, s_r, s_m, s_ii, s_mat = [], [], [], [], [], [], [], [], [], []
        for f, b, centre, q_turn, size in clumps:
            c = f._clump
            scale = size / c["reference_radius"]
            q = quaternion_multiply(q_turn, c["axes"])  # principal axes -> world
            rot = rotation_matrix(q)
            mass = float(np.float32(c["mass"] * scale**3))
            moments = (c["moments"] * scale**5).astype(np.float32).astype(np.float64)
            offsets = c["offsets"] * scale
            arms = offsets @ rot.T
            w = f.angular_velocity
            b_slot.append(b)
            b_x.append(centre)
            b_v.append(f.velocity)
            b_l.append(moments * (rot.T @ w))
            b_w.append(w)
            b_q.append(q)
            b_rot.append(rot)
            b_m.append(mass)
            b_i.append(moments)
            k = len(offsets)
            first = int(f._body_first[int(np.searchsorted(f._body_slots, b))])  # the reserved clump's first sphere
            s_slot.extend(range(first, first + k))
            s_x.extend(centre + arms)
            s_v.extend(f.velocity + np.cross(w, arms))
            s_w.extend([w] * k)
            s_q.extend([q] * k)
            s_off.extend(offsets)
            s_r.extend(c["radii"] * scale)
            s_m.extend([mass] * k)
            s_ii.extend([k / float(moments.min())] * k)
            s_mat.extend([f.material] * k)

        def arr(rows, dtype, width=None):
            values = np.asarray(rows, dtype=np.int32 if dtype is wp.int32 else np.float32)
            if width is not None:
                values = values.reshape(-1, width)
            return wp.array(values, dtype=dtype, device=device)

        def split(rows):  # float32 value and its round-off (the compensated pair)
            x = np.asarray(rows, dtype=np.float64).reshape(-1, 3)
            hi = x.astype(np.float32)
            return arr(hi, wp.vec3, 3), arr(x - hi.astype(np.float64), wp.vec3, 3)

        bx, bx_low = split(b_x)
        wp.launch(insert_bodies, dim=len(b_slot), device=device, inputs=[
            arr(b_slot, wp.int32), bx, bx_low, arr(b_v, wp.vec3, 3), arr(b_l, wp.vec3, 3), arr(b_w, wp.vec3, 3),
            arr(b_q, wp.quat, 4), arr(b_m, float), arr(b_i, wp.vec3, 3),
            bs.positions, bs.position_residuals, bs.velocities, bs.angular_momenta, bs.angular_velocities,
            bs.orientations, bs.forces, bs.torques, bodies.mass, bodies.inv_mass, bodies.inertia, bodies.active])
        sx, sx_low = split(s_x)
        state = sim.state
        wp.launch(insert_clump_spheres, dim=len(s_slot), device=device, inputs=[
            arr(s_slot, wp.int32), sx, sx_low, arr(s_v, wp.vec3, 3), arr(s_w, wp.vec3, 3), arr(s_q, wp.quat, 4),
            arr(s_off, wp.vec3, 3), arr(s_r, float), arr(s_m, float), arr(s_ii, float), arr(s_mat, wp.int32),
            state.positions, state.position_residuals, state.velocities, state.angular_velocities, state.orientations,
            state.forces, state.torques, bodies.sphere_offset, m.particle_radius, m.particle_mass,
            m.particle_inv_mass, m.particle_inv_inertia, m.particle_material, m.particle_active,
            sim.contacts_history.count])
        if sim.solver.search.cover_slot(int(max(s_slot))):
            sim._graphs.clear()  # captured over fewer slots
        # host copies (energy reports read them)
        slots = np.array(s_slot)
        r32 = np.asarray(s_r, dtype=np.float32).astype(np.float64)
        mats = np.array(s_mat, dtype=np.int32)
        dens = np.array([mat.density for mat in m.materials])[mats]
        m.host["radius"][slots] = r32
        m.host["mass"][slots] = np.array(s_m)
        m.host["inertia"][slots] = 0.4 * (4.0 / 3.0 * math.pi * r32**3 * dens) * r32**2
        m.host["material"][slots] = mats
        bodies.host["mass"][b_slot] = b_m
        bodies.host["inertia"][b_slot] = np.array(b_i)
        body_spin = np.array([r.T @ np.asarray(w, dtype=np.float32) for r, w in zip(b_rot, b_w)])  # body frame
        self._book(np.asarray(b_m, dtype=np.float64), 0.5 * np.sum(np.array(b_i) * body_spin * body_spin, axis=1),
                   np.asarray(b_v, dtype=np.float32), b_x)
        self._number(slots)

    # -- checkpoints (warpdem.checkpoint) ----------------------------------------------------
    def checkpoint_state(self) -> dict:
        """Each factory's running totals, pending draw and random state; the energy inserted."""
        from .checkpoint import FactoriesState

        return {**FactoriesState(self).checkpoint_state(), "inserted_energy": self.inserted_energy}

    def restore_state(self, data: dict) -> None:
        from .checkpoint import FactoriesState

        FactoriesState(self).restore_state(data)
        # a checkpoint written before the factories booked their energy: the ledger's own slot
        # books (restored with it) hold what was inserted until then
        self.inserted_energy = float(data.get("inserted_energy", 0.0))
        # the device arrays (restored by the checkpoint) hold the inserted clumps' mass and inertia
        bodies = self.simulation.model.bodies
        for f in self.factories:
            if f._clump is not None and bodies is not None:
                rows = f._body_slots
                bodies.host["mass"][rows] = bodies.mass.numpy()[rows].astype(np.float64)
                bodies.host["inertia"][rows] = bodies.inertia.numpy()[rows].astype(np.float64)
