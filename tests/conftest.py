import sys
from pathlib import Path

import pytest

TESTS = Path(__file__).parent
sys.path.insert(0, str(TESTS))  # the helper modules problems.py and exact.py

ALL = "every test of the module"
# The tests that `make test-fast` (pytest -m "not slow") leaves out, by module (relative to tests/) and function:
# the tests that take seconds each (mostly 2 s or more in the full suite on 2 CPU cores, parametrized cases counted
# together). They are runs to a limit (convergence against exact answers, seeds, long runs, Adam loops), the examples
# end to end (CLI runs, datasets, figures), subprocesses and spawned ranks, vmap and a fullgraph compile, and the
# design test that watches every write. `make test` runs them.
SLOW = {
    "test_alm.py": ("test_long_infeasible_run_stays_finite_with_right_statuses",),
    "test_batch.py": (
        "test_an_ik_batch_of_20_runs_each_problem_as_its_single_run",
        "test_as_one_problem_of_stacked_rows_a_hard_problem_holds_back_every_other",
        "test_adam_batch_is_bit_for_bit_the_separate_loops",
    ),
    "test_convergence.py": ALL,
    "test_design.py": ("test_every_write_of_state_is_made_by_apply",),
    "test_distributed.py": (
        "test_two_ranks_equal_one_process_over_the_union",
        "test_mismatched_shapes_fail_on_every_rank_with_a_clear_error",
        "test_the_default_method_on_two_ranks_equals_one_process_over_the_union",
    ),
    "test_ecosystem.py": ("test_vmap_solves_many_small_problems_at_once", "test_functional_core_compiles_fullgraph"),
    "test_practical.py": ALL,
    "test_quickstart.py": ("test_the_quickstart_reports_the_hierarchy",),
    "test_shift.py": (
        "test_exact_inner_solves_reach_1e_6_by_30_with_no_wrong_status_from_10",
        "test_the_printed_shift_interval_holds_the_exact_shift",
        "test_a_level_touching_a_curved_one_above_reaches_1e_5_by_30",
        "test_the_documented_lbfgs_driver_reaches_1e_6_by_100_on_the_touching_cases",
        "test_the_default_is_invariant_to_a_common_scale_of_residuals_with_tolerance",
        "test_under_adam_an_infeasible_level_s_multipliers_stop_growing_once_its_shift_is_known",
    ),
    "test_staged.py": (
        "test_an_infeasible_level_touching_a_curved_level_reaches_1e_6_within_100",
        "test_differential_ik_stacks_converge_to_1e_6_within_30_outer_iterations",
        "test_under_adam_with_the_defaults_the_shift_settles_near_the_truth",
        "test_random_three_level_qps_reach_1e_6_within_100",
        "test_inexact_inner_solves_never_present_a_wrong_shift_as_settled",
        "test_reference_cases_reach_1e_6_within_30_outer_iterations",
        "test_the_near_degenerate_ik_seed_11_is_reported_not_settled",
    ),
    "test_status.py": ("test_reference_cases_with_exact_inner_solves_read_right_from_iteration_8",),
    "examples/toy_car/test_expert_dataset.py": (
        "test_the_expert_reproduces_the_paper_s_conflict",
        "test_corrupt_or_mismatched_cache_is_regenerated",
        "test_load_or_generate_gives_the_same_dataset_from_cache_or_seed",
    ),
    "examples/toy_car/test_lanes.py": ("test_cli_on_a_tiny_run",),
    "examples/toy_car/test_figures.py": (
        "test_every_figure_of_a_run_carries_the_run_caption",
        "test_fig4_has_integer_ticks_on_the_outer_iteration_axis",
        "test_fig1_shows_the_direction_the_car_drives",
    ),
    "examples/toy_car/test_reliability.py": (
        "test_two_concurrent_runs_into_one_out_one_refused_nothing_corrupt",
        "test_the_lock_refusal_truly_says_a_killed_run_frees_the_lock",
        "test_cli_records_the_configuration_of_a_resumed_run_only_if_it_matches",
        "test_a_second_run_into_the_same_out_is_refused_while_the_first_holds_it",
        "test_a_broken_dataset_cache_is_regenerated",
    ),
    "examples/toy_car/test_train_cli.py": (
        "test_progress_is_a_line_log_off_a_terminal_unless_a_bar_is_asked_for",
        "test_torchrun_two_ranks_on_cpu",
        "test_cli_end_to_end_tiny",
    ),
}


def pytest_collection_modifyitems(config, items):
    """Marks SLOW's tests `slow`; a name in SLOW that its module no longer defines is an error, so the list stays
    true through renames."""
    checked = set()
    for item in items:
        path = Path(item.path)
        if not path.is_relative_to(TESTS) or (names := SLOW.get(path.relative_to(TESTS).as_posix())) is None:
            continue
        if names != ALL and path not in checked:
            checked.add(path)
            if missing := [name for name in names if not hasattr(item.module, name)]:
                raise pytest.UsageError(f"tests/conftest.py SLOW names {missing}, which {path.name} does not "
                                        "define: rename them there too (or remove them)")  # fmt: skip
        if names == ALL or getattr(item, "originalname", None) in names:
            item.add_marker(pytest.mark.slow)
