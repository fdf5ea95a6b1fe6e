"""Studies of accuracy against cost: a grid of settings over a scene, run through Dask, each
run compared with a reference (see :mod:`warpdem.study.cases`, :mod:`~warpdem.study.measure`,
:mod:`~warpdem.study.distribute`, :mod:`~warpdem.study.report`; ``warpdem sweep --help``)."""

from .cases import TABLE_1_AXES, TABLE_1_REFERENCE, Case, StudySpec, study_from_scene
from .distribute import gpu_worker_specs, load_records, make_client, run_study
from .measure import run_case
from .report import build_report, pareto_front, relative_difference, write_report

__all__ = ["TABLE_1_AXES", "TABLE_1_REFERENCE", "Case", "StudySpec", "build_report", "gpu_worker_specs",
           "load_records", "make_client", "pareto_front", "relative_difference", "run_case", "run_study",
           "study_from_scene", "write_report"]
