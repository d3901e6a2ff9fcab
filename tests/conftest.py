"""Test markers: ``e2e`` for every browser test (all of tests/e2e), ``slow`` for those and the tests in ``SLOW``.

The fast loop is ``python -m pytest -m "not slow"``, about two minutes on two cores; CI runs everything. ``SLOW`` is
kept here, not as decorators, so that one file says what the fast loop leaves out. Each entry was measured with
``--durations``: a test whose slowest case takes 2 s of wall time or more on the shared 2-core machine (under the
load of other jobs) is slow. The comments give the CPU seconds of the first entries, the wall seconds of the rest.

An entry names a test function (``file::function`` or ``file::Class::function``, parameters left out) or a whole
file; an entry whose file or function no longer exists fails the run (checked by reading the file), so the list
cannot silently go stale when a test is renamed.
"""
from __future__ import annotations

import ast
from pathlib import Path

import pytest
from hypothesis import settings

# Hypothesis fails an example that runs over 200 ms by default: a wall-clock assertion, off for every test here.
settings.register_profile("affviz", deadline=None)
settings.load_profile("affviz")

E2E_DIR = Path(__file__).parent / "e2e"

SLOW: frozenset[str] = frozenset({
    # CPU seconds of the slowest case (this process and its subprocesses), measured 2026-12-17.
    "tests/test_default_models.py::test_a_tiny_training_run_lowers_the_loss_and_loads",  # 7 s
    "tests/test_default_models.py::test_an_interrupted_training_run_resumes_to_the_same_result",  # 7 s
    "tests/test_default_models.py::test_both_models_run_with_networking_disabled",  # 6 s
    "tests/test_eval_protocol.py::test_noise_sweep_table_and_plot",  # 10 s
    "tests/test_eval_protocol.py::test_predict_then_eval_equals_running_the_model",  # 63 s
    "tests/test_eval_protocol.py::test_votes_and_official_seeds",  # 11 s
    "tests/test_examples.py::test_02_evaluate_a_model",  # 16 s
    "tests/test_examples.py::test_05_compare_saved_predictions",  # 18 s
    "tests/test_multiprocess.py::test_first_saves_of_a_plain_folder_from_four_processes_leave_no_orphan_files",  # 7 s
    "tests/test_multiprocess.py::test_four_processes_saving_different_samples_of_one_file_lose_nothing",  # 9 s
    "tests/test_multiprocess.py::test_two_processes_saving_from_one_base_version_never_both_succeed",  # 8 s
    "tests/test_nothing_lost.py::test_sigkill_during_a_burst_of_saves",  # 6 s
    "tests/test_pointnet2.py::test_a_sample_does_not_depend_on_its_batch_when_starts_are_fixed",  # 8 s
    "tests/test_pointnet2.py::test_encoder_and_decoder_equal_the_reference",  # 10 s
    "tests/test_pointnet2.py::test_seeded_generator_is_deterministic_and_leaves_the_global_rng_alone",  # 9 s
    "tests/test_pointnet2.py::test_seeded_like_the_reference_three_draws_per_forward",  # 8 s
    "tests/test_pointnet2.py::test_training_mode_equals_the_reference",  # 27 s
    "tests/test_port_great.py::test_a_batch_gives_each_sample_its_own_output",  # 6 s
    "tests/test_port_great.py::test_reference_state_dict_names_and_shapes",  # 5 s
    "tests/test_port_iagnet.py::test_a_batch_gives_each_sample_its_own_output",  # 10 s
    "tests/test_port_iagnet.py::test_checkpoint_round_trip_through_the_public_loader",  # 6 s
    "tests/test_port_pointrefer.py::test_state_dict_names_and_shapes_are_the_reference",  # 5 s
    "tests/test_ports_cli.py::test_port_checkpoint_eval_predict_roundtrip",  # 49 s
    "tests/test_readme_example.py::test_readme_model_example_evaluates",  # 6 s
    "tests/test_security.py::test_a_planted_resume_snapshot_is_refused_and_does_not_run",  # 6 s
    "tests/test_security.py::test_image_bombs_are_refused_before_decoding",  # 8 s
    "tests/test_security.py::test_read_image_checks_pixels_before_decoding",  # 5 s
    "tests/test_security.py::test_the_operator_allows_folders_and_code_explicitly",  # 12 s
    "tests/test_serve.py::test_the_page_opens_while_a_model_loads_and_its_pane_says_so",  # 5 s
    # Whole files: each test trains an actionability model (or shares a module fixture that does), 5-30 s each.
    "tests/test_maal.py",
    "tests/test_where2act.py",
    "tests/test_actionability_cli.py",
    # Wall seconds of the slowest case under load (the cut at 2 s), measured 2026-12-17 evening.
    "tests/test_format_partnet.py::test_affviz_info_runs_on_the_demo_without_loading_physics",  # 4 s
    "tests/test_articulated_record.py::test_a_killed_run_resumes_to_the_records_of_an_unstopped_parallel_one",  # 30 s
    "tests/test_articulated_record.py::test_simulated_trials_read_back_identically_and_a_rerun_adds_nothing",  # 15 s
    "tests/test_articulated_record.py::test_a_second_run_of_the_same_primitive_is_refused_while_one_records",  # 5 s
    "tests/test_articulated_record.py::test_an_unknown_primitive_is_a_clear_error_and_writes_nothing",  # 6 s
    "tests/test_articulated_dataset.py::test_opening_a_dataset_and_sampling_loads_no_physics",  # 4 s
    "tests/test_default_models.py::test_text_encoder_matches_transformers",  # 5 s
    "tests/test_edit_crash.py::test_sigkill_during_a_burst_of_strokes_loses_no_acknowledged_stroke",  # 4 s
    "tests/test_edit_crash.py::test_stopping_the_server_writes_its_deferred_saves",  # 5-7 s (a real affviz serve)
    "tests/test_write_back.py::test_sigkill_in_the_middle_of_a_rewrite_loses_no_acknowledged_save",  # 1.5-3.5 s
    "tests/test_eval.py::test_eval_json_matches_hand_computation",  # 3 s
    "tests/test_eval.py::test_eval_table_prints_auc_and_aiou_times_100",  # 3 s
    "tests/test_eval.py::test_train_command_reaches_the_training_options",  # 3 s
    "tests/test_eval.py::test_unknown_model_is_a_clear_error",  # 3 s
    "tests/test_eval_protocol.py::test_bad_saved_predictions_are_skipped_with_the_file_named",  # 3 s
    "tests/test_eval_protocol.py::test_predict_refuses_a_folder_that_is_not_its_own",  # 5 s
    "tests/test_eval_protocol.py::test_saved_predictions_give_hand_computed_tables",  # 4 s
    "tests/test_examples.py::test_01_open_a_dataset",  # 2 s
    "tests/test_examples.py::test_03_write_a_plugin_model",  # 4 s
    "tests/test_examples.py::test_04_batch_correct_labels",  # 5 s
    "tests/test_format_native.py::test_optional_ply_pcd_npz_and_text_points",  # 3 s
    "tests/test_metrics.py::test_matches_reference_on_random_inputs",  # 4 s
    "tests/test_nothing_lost.py::test_laso_files_are_never_torn_by_sigkill",  # 3 s
    "tests/test_pointnet2.py::test_fps_equals_the_reference_loop",  # 6 s
    "tests/test_port_great.py::test_ddp_checkpoint_round_trip_through_the_public_loader",  # 6 s
    "tests/test_port_great.py::test_registry_lists_the_ports_without_importing_transformers",  # 3 s
    "tests/test_port_iagnet.py::test_forward_does_not_scale_the_callers_boxes",  # 3 s
    "tests/test_port_iagnet.py::test_fps_starts_are_the_reference_draws_after_manual_seed",  # 3 s
    "tests/test_port_pointrefer.py::test_checkpoint_round_trip_is_bitwise",  # 2 s
    "tests/test_port_pointrefer.py::test_forward_equals_the_restated_reference",  # 6 s
    "tests/test_port_pointrefer.py::test_importing_the_port_does_not_import_transformers",  # 4 s
    "tests/test_port_pointrefer.py::test_padding_tokens_reach_the_gpb_but_not_the_decoder_average",  # 3 s
    "tests/test_port_pointrefer.py::test_predict_draws_the_starts_as_the_reference_after_seed_torch",  # 2 s
    "tests/test_port_pointrefer.py::test_threads_share_one_model",  # 5 s
    "tests/test_ports_cli.py::test_missing_text_encoder_says_what_to_place_where",  # 4 s
    "tests/test_security.py::test_add_a_model_from_the_page_runs_no_code_and_tells_nothing_about_paths",  # 13 s
    "tests/test_security.py::test_the_author_field_cannot_impersonate",  # 13 s
    "tests/test_port_great.py::test_checkpoint_and_roberta_are_required",  # 6 s (its fixture builds GREAT)
    "tests/test_security.py::test_a_token_set_by_the_operator_is_needed_on_loopback_too",  # 2 s
    "tests/test_security.py::test_a_websocket_from_another_origin_gets_nothing",  # 3 s
    "tests/test_security.py::test_beyond_loopback_the_page_and_websocket_need_the_token",  # 6 s
    "tests/test_security.py::test_names_reach_the_markdown_escaped",  # 8 s
    "tests/test_serve.py::test_serve_prints_url_serves_page_and_stops_on_ctrl_c",  # 2 s
    "tests/test_trust_store.py::test_temp_files_of_a_live_writer_are_left_alone",  # 3 s
    "tests/test_actions_panel.py::test_try_it_plays_the_pull_and_leaves_the_drawer_out",  # 5 s wall (SAPIEN, 20 fps)
    # wall seconds, measured 2026-12-18
    "tests/test_default_2d.py",  # 26 s (its module fixture loads both encoders), 11 s the command's training
    "tests/test_iagnet2d.py::test_training_lowers_the_loss_and_checkpoint_round_trips",  # 4 s
    "tests/test_eval_2d_cli.py",  # 3-4 s each (a subprocess imports torch and the model)
    "tests/test_demo2d.py::test_a_build_is_deterministic_and_does_not_replace_a_foreign_folder",  # 3 s
    "tests/test_demo2d.py::test_rows_name_known_affordances_with_an_instruction_and_the_split_of_the_3d_object",  # 2 s
    "tests/test_highlighter_cli.py",  # 4-23 s each (subprocesses import torch and transformers)
    # 24 s
    "tests/test_highlight_search.py::test_a_search_killed_half_way_resumes_to_the_table_of_an_unstopped_one",
    # 16 s
    "tests/test_highlight_search.py::test_the_tables_of_a_2x1_grid_match_a_hand_computation_and_a_second_run_does_nothing",
    # 4 s
    "tests/test_highlight_search.py::test_a_search_stopped_after_one_run_resumes_and_a_wider_grid_reuses_the_runs_it_shares",
    "tests/test_highlighter.py::test_toy_scorer_highlights_the_known_region",  # 8 s
    "tests/test_highlight_panel.py",  # 10-13 s (a real App and viser server per test)
    "tests/test_clip_loader.py::test_a_tiny_random_clip_folder_loads_frozen_with_its_own_input_size",  # 6 s (fixture)
    "tests/test_eval_settings.py::test_the_table_is_evaluate_run_on_each_setting",  # 3 s (9 PIADv2 evaluations)
    "tests/test_eval_settings.py::test_piad_has_seen_and_unseen_and_a_mapping_names_the_settings",  # 2.5 s (fixture)
    "tests/test_eval_settings.py::test_noise_sweep_runs_several_models_with_image_and_knowledge",  # 2.5 s (the plot)
    # batched inference (issue 17): wall seconds on the 2-core machine, quiet (and under a load average of ~12)
    "tests/test_batching.py::test_default_text_batch_equals_one_by_one",  # 4 s (11 s)
    "tests/test_batching.py::test_default_image_batch_equals_one_by_one",  # 3 s (8 s)
    "tests/test_batching.py::test_pointrefer_batch_equals_one_by_one",  # 12 s (full-size fusion, 11 passes)
    "tests/test_batching.py::test_iagnet_batch_equals_one_by_one",  # 7 s (full-size network, 11 passes)
    "tests/test_batching.py::test_eval_batch_size_8_prints_the_table_of_batch_size_1",  # 12 s (2 subprocesses)
    # lifting: 8 demo re-renders; a tiny DPT (the transformers import, 9-20 s, lands on whichever runs first)
    "tests/test_lifting.py::test_a_demo_image_lifted_with_its_depth_puts_the_object_pixels_on_its_surface",  # 6 s
    "tests/test_lifting.py::test_a_depth_model_from_a_local_folder_lifts_an_image",  # 12 s (fixture)
    "tests/test_lifting.py::test_a_bad_depth_model_folder_says_what_is_missing",  # 10 s alone (fixture)
    "tests/test_lifting.py::test_add_depth_rewrites_the_shipped_files_and_refuses_an_image_it_cannot_reproduce",  # 2 s
    "tests/test_queryme.py::test_a_few_training_steps_lower_the_loss",  # 2 s CPU (5 steps of a tiny QueryMe)
    # queryme on a subset of the demo: each training run lifts its 96 images and encodes its knowledge text
    "tests/test_queryme_model.py::test_a_trained_checkpoint_answers_a_task_through_the_registry",  # 10 s (fixture)
    "tests/test_queryme_model.py::test_an_interrupted_training_run_resumes_to_the_same_weights",  # 30 s (3 runs)
    "tests/test_queryme_model.py::test_train_eval_and_the_noise_sweep_on_the_command_line",  # 15 s
    "tests/test_queryme_model.py::test_piadv2_trains_with_a_depth_model_or_as_the_2d_image_ablation",  # 40 s
    # the 3D interaction: the first page test builds the PIAD fixture and starts the App (5 s wall)
    "tests/test_hoi_view.py::test_the_pane_is_beside_the_object_at_its_size_with_the_models_anchors",
    # queryme in the page: every test needs the module's checkpoint (13 s wall: a 1-epoch training run), the rest
    # start an App with the model (1-3 s wall each)
    "tests/test_queryme_page.py",
    # the dataset metrics kept on disk: the file's first test imports the model registry (4 s wall)
    "tests/test_metrics_cache.py::test_a_restarted_server_reuses_every_row_and_scores_nothing",
    # --ray on a local Ray cluster: each test starts workers that load default-text (11-34 s wall, 80 under load)
    "tests/test_ray.py",
    # bench scale's builders at a tiny size: the PIAD case writes and parses 30 text files, the 1M-point native
    # case 24 MB (6 s / 5 s wall); the cache test builds PIAD (3 s wall)
    "tests/test_bench_scale.py::test_a_built_dataset_opens_in_its_real_layout_with_the_asked_counts_and_no_problem",
    "tests/test_bench_scale.py::test_the_second_build_is_the_cached_folder_untouched",
    "tests/test_bench_scale.py::test_two_builds_write_the_same_bytes",   # 1M-point case: 48 MB written (2-5 s wall)
    # the fast PIAD parser against loadtxt: 12 random full-size files; every point file of two fixtures (6 s wall)
    "tests/test_piad_parser.py::test_random_files_equal_loadtxt",
    "tests/test_piad_parser.py::test_the_fixtures_point_files_read_fast",
})


@pytest.fixture(scope="session")
def clip_folder(tmp_path_factory) -> Path:
    """A tiny random-weight transformers CLIP folder (``write_clip_folder``): the highlighter's CLIP in the tests,
    as ``--clip`` / ``$AFFVIZ_CLIP``. Nothing is downloaded."""
    from affviz.benchmarks.fixtures import write_clip_folder

    return write_clip_folder(tmp_path_factory.mktemp("clip"))


@pytest.fixture(scope="module")
def one_torch_thread():
    """One intra-op torch thread for a module's tests: on a shared 2-core machine two threads spin against other
    jobs (about 5x slower). Use with ``pytestmark = pytest.mark.usefixtures("one_torch_thread")``."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def _slow_key(item: pytest.Item) -> tuple[str, str]:
    """(file, file::function) of a test, relative to the repository, without its parameters."""
    nodeid = item.nodeid.split("[", 1)[0]
    return nodeid.split("::", 1)[0], nodeid


def _stale(root: Path) -> list[str]:
    """The SLOW entries whose file, or whose test in that file, no longer exists (read with ast, not collected)."""
    stale = []
    for entry in sorted(SLOW):
        file, *names = entry.split("::")
        path = root / file
        if not path.is_file():
            stale.append(entry)
            continue
        scope: list[ast.stmt] = ast.parse(path.read_text(encoding="utf-8")).body
        for name in names:
            found = [n for n in scope if isinstance(n, (ast.FunctionDef, ast.ClassDef)) and n.name == name]
            if not found:
                stale.append(entry)
                break
            scope = found[0].body
    return stale


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    stale = _stale(config.rootpath)
    if stale:
        raise pytest.UsageError(f"tests/conftest.py SLOW names tests that no longer exist: {stale}")
    for item in items:
        file, function = _slow_key(item)
        e2e = E2E_DIR in Path(item.path).parents
        if e2e:
            item.add_marker(pytest.mark.e2e)
        if e2e or file in SLOW or function in SLOW:
            item.add_marker(pytest.mark.slow)


@pytest.fixture(scope="session")
def tiny_dpt(tmp_path_factory) -> Path:
    """A DPT depth-estimation model with random weights, built from a small config and saved like a download."""
    from transformers import DPTConfig, DPTForDepthEstimation, DPTImageProcessor

    folder = tmp_path_factory.mktemp("dpt")
    config = DPTConfig(hidden_size=16, num_hidden_layers=4, num_attention_heads=2, intermediate_size=32,
                       image_size=32, patch_size=8, backbone_out_indices=[0, 1, 2, 3], neck_hidden_sizes=[8, 8, 8, 8],
                       fusion_hidden_size=8, head_hidden_size=8, reassemble_factors=[4, 2, 1, 0.5])
    DPTForDepthEstimation(config).save_pretrained(folder)
    DPTImageProcessor(size={"height": 32, "width": 32}).save_pretrained(folder)
    return folder
