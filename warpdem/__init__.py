"""warpdem: Discrete Element Method for bulk-material handling on NVIDIA Warp.

    import warpdem as wd
    rock = wd.Material(density=2500.0, shear_modulus=1e8, poisson_ratio=0.25,
                       restitution=0.5, static_friction=0.5, rolling_friction=0.05)
    scene = wd.Scene(gravity=(0.0, 0.0, -9.81))
    scene.add_plane((0, 0, 0), (0, 0, 1), rock)
    scene.add_sphere((0, 0, 0.1), 0.01, rock)
    sim = wd.Simulation(scene, contact_model="hertz_mindlin", rayleigh_fraction=0.2)
    sim.run(0.5)
"""

import os as _os

# Running from a source checkout (not installed): kernels/ sits beside warpdem/ and is the
# ``warpdem.kernels`` subpackage, as pyproject.toml maps it on install.
_checkout_kernels = _os.path.join(_os.path.dirname(_os.path.dirname(__file__)), "kernels")
if not _os.path.isdir(_os.path.join(_os.path.dirname(__file__), "kernels")) and _os.path.isfile(
    _os.path.join(_checkout_kernels, "contacts.py")
):
    import importlib.util as _util
    import sys as _sys

    if "warpdem.kernels" not in _sys.modules:
        _spec = _util.spec_from_file_location(
            "warpdem.kernels", _os.path.join(_checkout_kernels, "__init__.py"),
            submodule_search_locations=[_checkout_kernels])
        _module = _util.module_from_spec(_spec)
        _sys.modules["warpdem.kernels"] = _module
        _spec.loader.exec_module(_module)

import warp as _wp

# Warp's start-up and module-load lines are noise for users; warnings and errors still show
if _wp.config.log_level < _wp.LOG_WARNING:
    _wp.config.log_level = _wp.LOG_WARNING

from .conveyor import Conveyor, Skirts
from .factory import TONNE_PER_HOUR, Discrete, Factory, Fixed, Normal, Region, SizeDistribution, Uniform
from .geometry import Surface, load_mesh
from . import shapes
from .clumps import ClumpTemplate
from .contact_models import CONTACT_MODELS, ContactModel, HertzMindlin, LinearSpringDashpot, register_contact_model
from .errors import CapacityError, SimulationUnstableError
from .materials import Interaction, Material
from .scene import Scene
from .energy import EnergyReport
from .simulation import Simulation
from .solver import ContactReport
from .timestep import hertz_contact_time, hertz_peak_force, hertz_peak_overlap, rayleigh_time_step

__version__ = "0.1.0"

__all__ = [
    "CONTACT_MODELS", "ClumpTemplate", "shapes", "CapacityError", "ContactModel", "ContactReport", "EnergyReport", "HertzMindlin",
    "Interaction", "LinearSpringDashpot", "Material", "Scene", "Simulation", "SimulationUnstableError",
    "hertz_contact_time", "hertz_peak_force", "hertz_peak_overlap", "rayleigh_time_step",
    "register_contact_model",
    "Conveyor", "Skirts", "Discrete", "Factory", "Fixed", "Normal", "Region", "SizeDistribution", "Uniform",
    "Surface", "TONNE_PER_HOUR", "load_mesh",
]
