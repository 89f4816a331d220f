"""Campaigns: many in-process runs on Dask distributed, one table of results.

By idea: the spec (``spec``), generated families (``families``), the cases and one case on a worker
(``cases``), the table and its statistics (``results``), the campaign on Dask (``campaign``) and its
picture (``report``). The spec format is in docs/usage.md.
"""

from twin.sweep.campaign import run_sweep
from twin.sweep.cases import ESTIMATE_CHECK_STEP, RESULT_COLUMNS, Case, expand, run_case, write_cases
from twin.sweep.families import MIN_SEPARATION_UM, family_scenario
from twin.sweep.report import plot_report
from twin.sweep.results import format_summary, read_results, summarise, wilson
from twin.sweep.spec import DEFAULT_BASE, ControllerSpec, Family, Spec, SpecError, load_spec

__all__ = [
    "run_sweep", "ESTIMATE_CHECK_STEP", "RESULT_COLUMNS", "Case", "expand", "run_case", "write_cases",
    "MIN_SEPARATION_UM", "family_scenario", "plot_report", "format_summary", "read_results", "summarise",
    "wilson", "DEFAULT_BASE", "ControllerSpec", "Family", "Spec", "SpecError", "load_spec",
]
