"""The disk primitive kind (`jaxrt.shapes.disk`): its test against an independent float64
formulation, the structures' builds over its bounds and overlaps, a closed-form render of an
ellipse (a disk under an uneven scale), its surface's derivatives, the scene file and Mitsuba's
disk. The structures' searches over disks among triangles and spheres (static and moving) are
checked against brute force wherever `accel_oracle.soup` / `moving_soup` are used."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxrt
from jaxrt.accel import build_accel, pack_shapes
from jaxrt.accel.primitives import ray_constants
from jaxrt.beam import check_beam_inputs
from jaxrt.errors import JaxrtError, SceneError
from jaxrt.scene.flatten import flatten
from jaxrt.shapes import disk

from accel_oracle import closest, disk_f64, random_disks, random_rays
from test_render import mean_at_film_samples, np_camera_ray, pixel_integrals, small_options

_disk_batch = jax.jit(jax.vmap(lambda o, d, row: disk.intersect(ray_constants(o, d), row, jnp.inf)))


def test_disk_test_matches_an_independent_float64_solution(rng):
    """One ray per disk, aimed near the ellipse's rim (a^2 + b^2 from 0.81 to 1.21) so that hits
    and misses are decided at the boundary: the hit flag agrees except within 1e-5 of the rim
    (float32 rounding of a and b), and t to float32's rounding. Rejects a test that drops the
    ellipse for a circle of |u| (a quarter of these rays flip) or an off-by-one-percent rim."""
    n = 20000
    rows = random_disks(rng, n).reshape(n, 9)
    c, u, v = rows[:, :3], rows[:, 3:6], rows[:, 6:9]
    ang, rad = rng.uniform(0, 2 * np.pi, n), rng.uniform(0.9, 1.1, n)
    target = c + (rad * np.cos(ang))[:, None] * u + (rad * np.sin(ang))[:, None] * v
    o = target + rng.normal(size=(n, 3)) * 2
    d = (target - o) / np.linalg.norm(target - o, axis=1, keepdims=True)
    o32, d32, rows32 = (x.astype(np.float32) for x in (o, d, rows))
    hit, t = (np.asarray(x) for x in _disk_batch(o32, d32, rows32))
    ref_t, ref_hit = disk_f64(o32.astype(np.float64), d32.astype(np.float64), rows32.astype(np.float64))
    near_rim = np.abs(rad - 1) < 1e-5
    assert 0.3 < ref_hit.mean() < 0.7
    np.testing.assert_array_equal(hit[~near_rim], ref_hit[~near_rim])
    # t's float32 error grows as 1 / cos of the ray to the plane (grazing rays): measured
    # |dt| / t * cos at most 1.9e-7 over these rays (3 ulp), so 1e-6 leaves 5x
    n = np.cross(rows32[:, 3:6], rows32[:, 6:9]).astype(np.float64)
    cos = np.abs(np.sum(d32 * n, 1)) / np.linalg.norm(n, axis=1)
    assert np.all(np.abs(t[hit] - ref_t[hit]) / ref_t[hit] * cos[hit] < 1e-6)


def test_every_structure_finds_the_disks_brute_force_finds_in_a_disk_only_scene(rng):
    """Every structure builds over the disks' own bounds, box overlaps and volume points (the
    soups elsewhere mix disks with triangles and spheres); here only disks, so a wrong bound or
    overlap shows as a missed disk. Brute force itself against the float64 reference first."""
    prims = pack_shapes({"disk": random_disks(rng, 300)})
    o, d = random_rays(rng, 2048, -1.5, 1.5)
    ref = closest(build_accel("brute", prims, chunk=128), o, d, cross_check=False)
    t64, hit64 = disk_f64(o[:, None].astype(np.float64), d[:, None].astype(np.float64), prims.rows[None].astype(np.float64))
    t64 = np.where(hit64, t64, np.inf)
    first, second = np.sort(t64, axis=1)[:, :2].T
    with np.errstate(invalid="ignore"):  # inf - inf where a ray misses every disk
        clear = np.isinf(first) | (second - first > 1e-4 * first)  # no two disks at (nearly) the same t
    np.testing.assert_array_equal(ref.prim[clear], np.where(np.isinf(t64.min(1)), -1, t64.argmin(1))[clear])
    assert 0.2 < (ref.prim >= 0).mean() < 0.99 and clear.mean() > 0.99
    for name in ("bvh", "bvh_stack", "grid", "kdtree", "octree", "nested_grid", "bsp"):
        got = closest(build_accel(name, prims), o, d, cross_check=False)
        np.testing.assert_array_equal(got.prim, ref.prim, err_msg=name)


def test_node_volumes_hold_disks_and_moving_disks_among_other_kinds_are_found(rng):
    """The stack BVH with each node volume (AABB, sphere, OBB, k-DOP: built from the disks'
    `volume_points`) finds what brute force finds on disks; and on triangles, spheres and disks
    together, moving (rows with both poses), the BVH's work queue and the grid find at time tau
    what brute force finds in the static scene built in numpy from the poses at tau (the three
    kinds' id ranges composed by `PrimitiveKinds`)."""
    from jaxrt.geometry.volumes import VOLUME_KINDS

    from accel_oracle import any_hits, assert_same, moving_soup, static_at
    prims = pack_shapes({"disk": random_disks(rng, 300)})
    o, d = random_rays(rng, 2048, -1.5, 1.5)
    ref = closest(build_accel("brute", prims, chunk=128), o, d, cross_check=False)
    for kind in VOLUME_KINDS:
        got = closest(build_accel("bvh_stack", prims, volume=kind), o, d, cross_check=False)
        np.testing.assert_array_equal(got.prim, ref.prim, err_msg=kind)
    moving = pack_shapes(*moving_soup(rng, 200, 10, 40))
    assert moving.rows.shape[1] == 18 and all(n > 0 for n in moving.counts.values())
    accels = [build_accel("bvh", moving), build_accel("grid", moving)]
    for tau in (0.0, 0.37, 1.0):
        static = build_accel("brute", static_at(moving, tau), chunk=128)
        ref = closest(static, o, d, cross_check=False)
        assert (ref.prim >= moving.first_ids[2]).sum() > 50  # rays that end on a disk
        t_max = rng.uniform(0.05, 2.0, len(o)).astype(np.float32)
        for accel in accels:
            assert_same(ref, closest(accel, o, d, np.inf, tau, cross_check=False))
            np.testing.assert_array_equal(any_hits(accel, o, d, t_max, tau, cross_check=False),
                                          any_hits(static, o, d, t_max, cross_check=False))


def test_box_overlap_is_conservative_and_tight(rng):
    """A box that holds a point of the ellipse is reported (never missed: the builds would lose the
    disk there); boxes far from the disk's plane are not."""
    rows = random_disks(rng, 4000).reshape(-1, 9)
    ang, rad = rng.uniform(0, 2 * np.pi, len(rows)), np.sqrt(rng.uniform(0, 1, len(rows)))
    on = rows[:, :3] + (rad * np.cos(ang))[:, None] * rows[:, 3:6] + (rad * np.sin(ang))[:, None] * rows[:, 6:9]
    half = rng.uniform(1e-4, 0.2, (len(rows), 3))
    center = on + rng.uniform(-1, 1, (len(rows), 3)) * half  # the box holds the point `on`
    assert disk.box_overlap(rows, center, half).all()
    n = np.cross(rows[:, 3:6], rows[:, 6:9])
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    away = on + n * (np.linalg.norm(half, axis=1) * 1.01)[:, None]  # beyond the box's reach from the plane
    assert not disk.box_overlap(rows, away, half).any()


def _ellipse_scene():
    """A diffuse disk of radius 1 in y = 0 scaled by (1.2, 1, 0.6): the ellipse x^2/1.44 + z^2/0.36
    <= 1, seen from above under a point light (as scenes/quad_point_light.toml's square)."""
    return jaxrt.Scene(
        camera=jaxrt.Camera(position=(0.0, 3.0, 0.0), look_at=(0.0, 0.0, 0.0), up=(0.0, 0.0, -1.0), fov=50.0, width=48, height=48),
        render=jaxrt.RenderSettings(spp=16, max_depth=1),
        materials={"grey": jaxrt.Material(diffuse=0.5)},
        lights=(jaxrt.PointLight(position=(0.3, 1.0, 0.2), intensity=(2.0, 2.0, 2.0)),),
        shapes=(jaxrt.Disk(center=(0.0, 0.0, 0.0), normal=(0.0, 1.0, 0.0), radius=1.0, material="grey",
                           transform=({"scale": [1.2, 1.0, 0.6]},)),))


def test_an_ellipse_under_a_point_light_matches_the_closed_form(key):
    """L = albedo / pi * I cos(theta) / r^2 on the ellipse, 0 off it: pixel by pixel against the
    numpy evaluation at the renderer's own film samples (the quad test's recipe: float32 against
    float64 only, 1e-3 relative, which a rim off by one percent or the unscaled circle fails at the
    edge pixels), and the image mean against the pixel integral within 1%."""
    scene = _ellipse_scene()
    c = jaxrt.compile_scene(scene)
    assert c.arrays.features.shape_kinds == ("disk",)
    options = small_options(spp=16)
    img = np.asarray(jaxrt.render(c.arrays, c.camera, key, options))
    cam, lp = scene.camera, np.asarray(scene.lights[0].position)

    def radiance(x, y):
        o, d = np_camera_ray(cam, x, y)
        t = -o[1] / d[..., 1]
        p = o + t[..., None] * d
        inside = (p[..., 0] / 1.2) ** 2 + (p[..., 2] / 0.6) ** 2 <= 1
        to_l = lp - p
        r2 = np.sum(to_l**2, -1)
        return np.where(inside, 0.5 / np.pi * 2.0 * (to_l[..., 1] / np.sqrt(r2)) / r2, 0.0)

    same = mean_at_film_samples(radiance, cam, key, options)
    lit = same > 0.05 * same.max()
    assert lit.mean() > 0.2
    np.testing.assert_allclose(img[..., 0][lit], same[lit], rtol=1e-3)
    assert np.all(img[..., 0][same == 0] == 0)
    exact = pixel_integrals(radiance, cam, 32)
    assert abs(img[..., 0].mean() / exact.mean() - 1) < 0.01


def test_the_surface_point_and_normal_have_the_derivatives_of_the_plane(key):
    """Forward mode through `disk.surface`: moving the disk's center along its normal by s moves
    the hit point of a fixed ray by s / cos along the ray (d p / d s = d / (d . n)), the normal
    not at all; against central differences."""
    c = jaxrt.compile_scene(_ellipse_scene())
    o, d = jnp.array([0.1, 3.0, 0.05]), jnp.array([0.05, -1.0, 0.02]) / jnp.linalg.norm(jnp.array([0.05, -1.0, 0.02]))

    def point(s):
        moved = eqx.tree_at(lambda a: a.shapes["disk"].rows, c.arrays, c.arrays.shapes["disk"].rows.at[0, 1].add(s))
        p, n, *_ = disk.surface(moved, o, d, jnp.int32(0), jnp.float32(2.9), jnp.float32(0.0), jnp.bool_(True))
        return p, n

    (p, n), (dp, dn) = jax.jvp(point, (jnp.float32(0.0),), (jnp.float32(1.0),))
    np.testing.assert_allclose(np.asarray(dp), np.asarray(d / d[1]), rtol=1e-5)
    np.testing.assert_allclose(np.asarray(dn), 0.0, atol=1e-7)
    eps = 1e-2
    fd = (np.asarray(point(jnp.float32(eps))[0]) - np.asarray(point(jnp.float32(-eps))[0])) / (2 * eps)
    np.testing.assert_allclose(np.asarray(dp), fd, rtol=1e-3)


def test_scene_file_disks_and_their_errors(tmp_path):
    """A TOML disk flattens to center +- radius in-plane axes (under any transform); a bad radius
    or a zero normal is refused with the file and the key."""
    path = tmp_path / "d.toml"
    base = '[materials.m]\ndiffuse = 0.5\n[[shapes]]\ntype = "disk"\nmaterial = "m"\ncenter = [1, 2, 3]\n'
    path.write_text(base + 'normal = [0, 0, 2]\nradius = 0.5\ntransform = [{ translate = [1, 0, 0] }]\n')
    geometry = flatten(jaxrt.load_scene(str(path))).geometry("disk")
    assert geometry.shape == (1, 3, 3)
    c, u, v = geometry[0]
    np.testing.assert_allclose(c, [2, 2, 3])
    np.testing.assert_allclose([np.linalg.norm(u), np.linalg.norm(v), u @ v], [0.5, 0.5, 0.0], atol=1e-12)
    np.testing.assert_allclose(np.cross(u, v) / 0.25, [0, 0, 1], atol=1e-12)
    for extra, key_name in (('normal = [0, 0, 1]\nradius = -1\n', "radius"), ('normal = [0, 0, 0]\n', "normal")):
        path.write_text(base + extra)
        with pytest.raises(SceneError, match=rf"d\.toml: shapes\[0\]\.{key_name}"):
            jaxrt.load_scene(str(path))


def test_mitsubas_disk_is_the_exact_ellipse_of_its_to_world(tmp_path):
    """Mitsuba's disk is the unit disk in z = 0 under `to_world`: imported, its rim is the image of
    the unit circle (any transform: here an uneven scale, a rotation and a translation)."""
    xml = tmp_path / "disk.xml"
    xml.write_text("""<scene version="3.0.0"><sensor type="perspective"/>
    <shape type="disk"><transform name="to_world"><scale x="0.5" y="0.2" z="1"/><rotate x="1" angle="30"/>
    <translate x="1" y="2" z="3"/></transform></shape></scene>""")
    c, u, v = flatten(jaxrt.load_scene(str(xml))).geometry("disk")[0]
    rot = np.radians(30)
    m = np.array([[0.5, 0, 0], [0, 0.2 * np.cos(rot), -np.sin(rot)], [0, 0.2 * np.sin(rot), np.cos(rot)]])
    np.testing.assert_allclose(c, [1, 2, 3], atol=1e-12)
    phi = np.linspace(0, 2 * np.pi, 7)
    rim = m @ np.stack([np.cos(phi), np.sin(phi), 0 * phi])  # Mitsuba's rim, minus the center
    local = np.linalg.lstsq(np.stack([u, v], 1), rim, rcond=None)[0]  # the same points in jaxrt's (u, v)
    np.testing.assert_allclose(np.stack([u, v], 1) @ local, rim, atol=1e-12)  # in the disk's plane
    np.testing.assert_allclose(np.sum(local**2, axis=0), 1.0, rtol=1e-12)  # on its rim


def test_beams_refuse_a_scene_with_disks(key):
    c = jaxrt.compile_scene(_ellipse_scene())
    with pytest.raises(JaxrtError, match="disk"):
        check_beam_inputs(c.arrays, c.camera, small_options(integrator="cook", filter="box"))


def test_a_disk_lights_emitter_is_the_disk_it_samples():
    """Rays see exactly the light that is sampled: the emitter flattened for a disk light is one
    disk whose center and in-plane axes are the light row's (`shading.lights`, what sampling and
    the pdf read), emitting the light's radiance from the side its normal points to."""
    from jaxrt.shading.lights import area_light_rows
    light = jaxrt.DiskLight(center=(0.2, 2.0, -0.3), normal=(0.3, -1.0, 0.2), radius=0.45, radiance=(3.0, 2.0, 1.0))
    scene = _ellipse_scene().replace(lights=(light,))
    flat = flatten(scene)
    (c, u, v), = flat.geometry("disk")[1:]  # after the scene's own disk
    row = area_light_rows([("disk", light)])[0][0]
    np.testing.assert_allclose(np.stack([c, u, v]), row[:9].reshape(3, 3), rtol=1e-6, atol=1e-7)
    n = np.cross(u, v)
    assert n @ np.asarray(light.normal) > 0
    np.testing.assert_allclose(np.pi * np.linalg.norm(n), row[12], rtol=1e-6)  # the area sampling divides by
    emitter = flat.materials[flat.shapes["disk"].material[1]]
    assert emitter.emission == light.radiance and len(flat.geometry("triangle")) == 0
