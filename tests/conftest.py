import glob
import os
import shutil
import subprocess
import tempfile

# Two host devices for the sharding tests (must be set before JAX starts its backend); everything
# else runs on the default device as before.
os.environ["XLA_FLAGS"] = os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2"

import jax  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

# Strict JAX in tests: implicit rank promotion hides shape bugs.
jax.config.update("jax_numpy_rank_promotion", "raise")

# One compile cache for the whole run, shared by the xdist workers and the fresh processes the CLI
# tests start (through the environment): a program that two modules build alike compiles once.
# It starts empty, so the suite's time is a fresh clone's; set JAXRT_COMPILE_CACHE to a folder of
# your own to keep it between runs (it is never removed then), or to off to run without one.
from jaxrt.compile_cache import ENV as _CACHE_ENV, default_cache_dir, use_compile_cache  # noqa: E402

_OWN_CACHE = _CACHE_ENV not in os.environ
if _OWN_CACHE:
    os.environ[_CACHE_ENV] = tempfile.mkdtemp(prefix="jaxrt-test-compile-cache-")
use_compile_cache(default_cache_dir())
# Start the backend now, with the flags above: a CLI command run in-process (run_cli) before any
# test had started it would configure the host itself, FMA-free by default, and every later test
# in that worker would then compute other bits (found: the pinned images changed after one did).
jax.devices()


def pytest_unconfigure(config):
    if _OWN_CACHE and not os.environ.get("PYTEST_XDIST_WORKER"):  # the process that made it removes it
        shutil.rmtree(os.environ[_CACHE_ENV], ignore_errors=True)

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SHARED_MESHES = os.path.join(os.path.dirname(REPO), "shared", "meshes")


@pytest.fixture
def key():
    return jax.random.key(1234)


@pytest.fixture
def rng():
    return np.random.default_rng(20261214)


BUILTIN_SPOT = os.path.join(REPO, "jaxrt", "data", "spot.obj")  # byte-identical to ../shared/meshes/spot.obj


def run_cli(args, cwd, capsys):
    """`jaxrt ARGS` in this process (compiled programs are shared with the module's other tests;
    a fresh process would pay a start and a compile): exit code, stdout and stderr like subprocess.run."""
    from jaxrt.cli import main

    capsys.readouterr()
    old = os.getcwd()
    os.chdir(cwd)
    try:
        code = main([str(a) for a in args])
    except SystemExit as e:  # argparse's usage errors
        code = e.code
    finally:
        os.chdir(old)
    out = capsys.readouterr()
    return subprocess.CompletedProcess(args, code, out.out, out.err)


# The tests left out by `-m "not slow"`: each took more than 10 s in a full run on this 2-core
# machine (mostly compiling its own programs), or would take over a left-out test's compile.
# Listed here, in one place, rather than decorated one by one; an entry that names no collected
# test is an error, so the list cannot go stale.
SLOW = {
    "test_accel.py": [
        "test_queue_handles_fewer_rays_than_lanes_and_no_rays",
        "test_structure_matches_brute_on_random_soup[bvh-midpoint-1]",
        "test_moving_primitives_match_brute_force_on_the_scene_at_that_time[brute-params3]",
        "test_axis_parallel_rays_through_grid_aligned_vertices_and_edges",
        "test_bvh_from_the_modeling_hierarchy",
        "test_cost_counters_are_consistent[bvh]",
        "test_cost_counters_are_consistent[grid]",
        "test_empty_and_single_primitive_scenes[bvh]",
        "test_empty_and_single_primitive_scenes[bvh_stack]",
        "test_empty_and_single_primitive_scenes[grid]",
        "test_grid_with_many_primitives_in_one_cell_and_origins_inside",
        "test_moving_primitives_match_brute_force_on_the_scene_at_that_time[bvh-params0]",
        "test_moving_primitives_match_brute_force_on_the_scene_at_that_time[bvh_stack-params1]",
        "test_moving_primitives_match_brute_force_on_the_scene_at_that_time[grid-params2]",
        "test_packets_match_single_rays_on_coherent_and_incoherent_rays",
        "test_structure_matches_brute_on_random_soup[bvh-median-4]",
        "test_structure_matches_brute_on_random_soup[bvh-sah-2-64]",
        "test_structure_matches_brute_on_random_soup[bvh_stack-sah-4]",
        "test_structure_matches_brute_on_random_soup[grid-0.2]",
        "test_structure_matches_brute_on_random_soup[grid-2.0-64]",
        "test_structure_matches_brute_on_random_soup[grid-8.0]",
        "test_structure_matches_brute_on_real_mesh[bsp]",
        "test_structure_matches_brute_on_real_mesh[bvh]",
        "test_structure_matches_brute_on_real_mesh[grid]",
        "test_structure_matches_brute_on_real_mesh[kdtree]",
        "test_structure_matches_brute_on_real_mesh[nested_grid]",
        "test_structure_matches_brute_on_real_mesh[octree]",
    ],
    "test_auto.py": [
        "test_the_geometric_terms_are_the_expected_tests_of_random_lines",
    ],
    "test_beam.py": [
        "test_a_panel_standing_on_a_floor_is_resolved_where_their_depth_order_flips",
        "test_a_floor_reaching_behind_the_camera_and_shading_match_supersampling",
        "test_cli_beams_writes_outputs_replays_its_manifest_and_keeps_finished_batches",
        "test_coverage_of_a_sphere_in_front_of_a_quad_is_exact",
        "test_more_primitives_than_layers_is_reported_unresolved",
        "test_shared_edges_are_covered_once",
        "test_small_off_axis_spheres_cover_their_exact_area",
    ],
    "test_disk.py": [
        "test_every_structure_finds_the_disks_brute_force_finds_in_a_disk_only_scene",
        "test_node_volumes_hold_disks_and_moving_disks_among_other_kinds_are_found",
        "test_an_ellipse_under_a_point_light_matches_the_closed_form",
    ],
    "test_distributed.py": [
        "test_area_light_irradiance_matches_closed_form[sphere]",
        "test_moving_sphere_shutter_interval_selects_the_pose",
        "test_adaptive_sampling_spends_samples_where_the_variance_is",
        "test_defocused_edge_matches_the_thin_lens_circle_of_confusion[4.0]",
        "test_area_light_irradiance_matches_closed_form[disk]",
        "test_area_light_irradiance_matches_closed_form[rectangle]",
        "test_absent_features_are_not_compiled",
        "test_every_feature_is_bitwise_deterministic_across_tiles[sobol]",
        "test_every_feature_is_bitwise_deterministic_across_tiles[stratified]",
        "test_forward_mode_derivatives_of_focus_and_aperture_match_finite_differences",
        "test_glossy_furnace_reflects_the_lobe_fraction_above_the_surface[1.0]",
        "test_glossy_furnace_reflects_the_lobe_fraction_above_the_surface[60.0]",
        "test_glossy_furnace_reflects_the_lobe_fraction_above_the_surface[8.0]",
        "test_glossy_reflection_approaches_the_mirror_as_the_exponent_grows",
        "test_shrinking_area_light_approaches_the_point_light",
    ],
    "test_fit.py": [
        "test_a_mask_hides_pixels_and_the_exposure_is_fitted",
        "test_cli_fit_prints_the_result_and_writes_the_fitted_render",
        "test_fit_falls_back_to_nelder_mead_where_the_image_carries_no_derivative",
        "test_fit_recovers_focus_distance_and_aperture_from_a_far_start",
        "test_fit_to_a_target_with_other_samples_is_accurate_from_a_far_start[7]",
        "test_fit_to_a_target_with_other_samples_is_accurate_from_a_far_start[11]",
        "test_forward_mode_derivatives_match_central_differences",
        "test_textured_quad_matches_the_closed_form_and_a_mesh_with_uvs_renders_the_same",
    ],
    "test_fit_failures.py": [
        "test_where_the_fit_fails_it_says_so[noisy target]",
        "test_where_the_fit_fails_it_says_so[textureless]",
    ],
    "test_pins.py": [f"test_example_scene_renders_its_pinned_bits[{os.path.basename(p)}]"
                     for p in glob.glob(os.path.join(REPO, "scenes", "*.toml"))],
    "test_render.py": [
        "test_manifest_re_renders_the_same_image_and_refuses_a_changed_scene",
        "test_interrupt_keeps_finished_tiles",
        "test_cli_adaptive_render_writes_sample_count_and_variance_channels",
        "test_the_wavefront_traces_the_ray_trees_of_the_stack_path_and_a_split_queue_gives_its_bits",
        "test_cli_default_scene_writes_finite_exr_and_png_and_a_second_run_compiles_nothing",
        "test_diffuse_quad_under_point_light_matches_closed_form",
        "test_every_structure_renders_the_brute_force_image",
        "test_forward_mode_derivatives_match_finite_differences",
        "test_mirror_shows_reflection_at_predicted_position",
        "test_same_key_same_bits_and_tiling_does_not_matter",
        "test_vmapped_sweep_equals_loop_of_renders",
    ],
    "test_reverse.py": [
        "test_reverse_and_forward_mode_match_each_other_and_central_differences",
    ],
    "test_sampling.py": [
        "test_stratified_is_unbiased_for_any_point_count[3]",
    ],
    "test_spatial.py": [
        "test_matches_brute_on_random_soup_closest_and_any_hit_with_consistent_counters[nested_grid-True-1.0]",
        "test_cli_selects_a_structure_and_its_parameters_and_the_manifest_records_them",
        "test_deep_trees_never_overflow_their_stack",
        "test_hard_cases_axis_parallel_rays_on_planes_empty_single_and_clumped_scenes",
        "test_matches_brute_on_random_soup_closest_and_any_hit_with_consistent_counters[bsp-]",
        "test_matches_brute_on_random_soup_closest_and_any_hit_with_consistent_counters[kdtree-20.0-0.0-4]",
        "test_matches_brute_on_random_soup_closest_and_any_hit_with_consistent_counters[kdtree-]",
        "test_matches_brute_on_random_soup_closest_and_any_hit_with_consistent_counters[nested_grid-]",
        "test_matches_brute_on_random_soup_closest_and_any_hit_with_consistent_counters[octree-]",
        "test_matches_brute_on_random_soup_closest_and_any_hit_with_consistent_counters[octree-True-2-2]",
        "test_moving_primitives_match_brute_force_on_the_scene_at_that_time[bsp]",
        "test_moving_primitives_match_brute_force_on_the_scene_at_that_time[kdtree]",
        "test_moving_primitives_match_brute_force_on_the_scene_at_that_time[nested_grid]",
        "test_moving_primitives_match_brute_force_on_the_scene_at_that_time[octree]",
    ],
    "test_aovs.py": [
        "test_aovs_see_the_radiance_renders_camera_samples",
        "test_cli_writes_the_aovs_asked_for_and_the_manifest_replays_them",
    ],
    "test_mitsuba_xml.py": [
        "test_cli_renders_an_xml_with_defines_and_its_manifest_replays_them",
        "test_jaxrt_renders_the_xml_as_mitsuba_does[cornell_box-2048-beyond20-None]",
        "test_jaxrt_renders_the_xml_as_mitsuba_does[textured_thinlens-256-beyond21-None]",
        "test_jaxrt_renders_the_xml_as_mitsuba_does[sky-128-beyond22-8]",
        "test_jaxrt_renders_the_xml_as_mitsuba_does[cornell_box_path-512-beyond23-None]",
        "test_jaxrt_renders_the_xml_as_mitsuba_does[envmap-256-beyond24-None]",
        "test_jaxrt_renders_the_xml_as_mitsuba_does[glass_and_mirror-256-beyond25-None]",
    ],
    "test_environment.py": [  # an environment map's lookup (a render at 64 spp) and 2^23 sampled directions
        "test_a_glossy_highlight_under_the_sky_converges_to_its_albedo",
        "test_a_diffuse_sphere_under_a_uniform_sky_reflects_albedo_times_radiance[path]",
        "test_missed_rays_see_the_map_as_mitsuba_looks_it_up",
        "test_the_maps_samples_have_the_density_they_report_and_integrate_its_light",
    ],
    "test_path.py": [
        "test_a_furnace_without_roulette_is_exact_at_every_depth[3]",
        "test_a_furnace_with_roulette_converges_to_the_series",
        "test_a_glass_sphere_in_a_white_furnace_disappears",
        "test_reverse_and_forward_mode_match_each_other_and_central_differences",
        "test_the_image_does_not_depend_on_tiles_batches_or_calls",
        "test_light_bsdf_and_mis_sampling_agree_and_each_wins_where_it_should[small light, diffuse]",
        "test_light_bsdf_and_mis_sampling_agree_and_each_wins_where_it_should[big light, sharp highlight]",
    ],
    "test_lights.py": [
        "test_forward_and_reverse_derivatives_through_solid_angle_sampling_match_central_differences",
    ],
    "test_instancing.py": [
        "test_shared_two_level_search_is_differentiable_through_the_surface",
        "test_two_level_search_matches_brute_force_over_flattened_instances[static]",
        "test_two_level_search_matches_brute_force_over_flattened_instances[moving]",
        "test_shared_instances_render_the_flattened_image",
        "test_reverse_mode_gradients_through_shared_instances_are_the_flattened_ones",
        "test_five_million_instanced_triangles_render_within_a_gigabyte",  # a fresh process
    ],
    "test_processes.py": [  # fresh processes; the argument checks (in-process) stay in the quick subset
        "test_two_processes_render_and_sweep_the_same_bits_as_one",
        "test_a_dead_member_ends_the_group_in_one_line_within_a_bounded_time",
        "test_a_group_that_never_assembles_is_reported_after_the_join_timeout",
        "test_sigterm_to_one_member_stops_the_group_and_process_0_writes_the_partial_image",
    ],
    "test_signals.py": [  # fresh processes; the import-window SIGTERM (no compile) stays in the quick subset
        "test_a_signal_during_the_compile_exits_with_its_status_and_writes_nothing[SIGINT]",
        "test_a_signal_during_the_compile_exits_with_its_status_and_writes_nothing[SIGTERM]",
        "test_a_signal_during_the_render_writes_the_finished_batches[SIGINT]",
        "test_a_signal_during_the_render_writes_the_finished_batches[SIGTERM]",
        "test_a_second_signal_quits_at_once_writing_nothing_more",
        "test_a_signal_while_python_imports_jax_exits_with_its_status[SIGINT]",
    ],
    "test_stability.py": [
        "test_rays_at_the_shared_edges_and_vertices_of_a_closed_mesh_all_hit_it[octree-100000]",
        "test_degenerate_shapes_render_finite_or_are_refused_by_name",
        "test_degenerate_triangles_are_never_hit_and_needles_are_hit_where_float64_says",
        "test_grazing_rays_over_a_tessellated_floor_find_the_brute_force_hits",
        "test_median_splits_cost_more_on_a_skewed_distribution_and_every_split_stays_exact",
        "test_rays_at_the_shared_edges_and_vertices_of_a_closed_mesh_all_hit_it[brute-100000]",
        "test_rays_at_the_shared_edges_and_vertices_of_a_closed_mesh_all_hit_it[bsp-100000]",
        "test_rays_at_the_shared_edges_and_vertices_of_a_closed_mesh_all_hit_it[bvh-1000000]",
        "test_rays_at_the_shared_edges_and_vertices_of_a_closed_mesh_all_hit_it[kdtree-100000]",
    ],
    "test_sweep.py": [
        "test_a_sweep_through_the_wavefront_equals_single_renders",
        "test_cli_sweep_writes_every_variant_a_contact_sheet_and_a_manifest",
        "test_light_and_albedo_sweep_match_the_closed_form",
        "test_sweep_equals_single_renders_and_does_not_depend_on_its_size",
        "test_two_devices_give_the_same_bits_as_one",
        "test_without_fma_a_sweep_equals_single_renders_bit_for_bit",
    ],
    "test_variance.py": [  # the independent sampler's and the one-replicate check stay in the quick subset
        "test_one_replicate_reports_no_variance",
        "test_variance_estimate_matches_the_spread_across_keys[stratified]",
        "test_variance_estimate_matches_the_spread_across_keys[sobol]",
    ],
    "test_volumes.py": [
        "test_bvh_volumes_on_a_real_mesh_axis_parallel_rays_in_vertex_planes_and_a_single_sphere_and_their_false_positives",
        "test_bvh_with_each_node_volume_matches_brute_force_and_counts_false_positives[aabb]",
        "test_bvh_with_each_node_volume_matches_brute_force_and_counts_false_positives[kdop]",
        "test_bvh_with_each_node_volume_matches_brute_force_and_counts_false_positives[obb]",
        "test_bvh_with_each_node_volume_matches_brute_force_and_counts_false_positives[sphere]",
    ],
}


def pytest_collection_modifyitems(config, items):
    wanted = {f"tests/{module}::{name}" for module, names in SLOW.items() for name in names}
    collected = {item.nodeid for item in items}
    modules = {item.nodeid.split("::")[0] for item in items}
    whole_files = not any("::" in arg for arg in config.args)  # (single tests asked for by node id: no check)
    stale = sorted(w for w in wanted if whole_files and w.split("::")[0] in modules and w not in collected)
    if stale:
        raise pytest.UsageError(f"tests/conftest.py SLOW names tests that do not exist: {stale}")
    for item in items:
        if item.nodeid in wanted:
            item.add_marker(pytest.mark.slow)
