"""Scene parsing and validation: every bad input names its key (exact properties)."""

import pytest

from pbem.errors import InputError
from pbem.scene import parse_scene, override, _check_overlaps
from pbem.presets import paper_bodies


def base(**kw):
    s = {"domain": {"box": [50.0, 50.0, 50.0], "flow": [1.0, 0.0, 0.0]},
         "mesh": {"size": 2.0},
         "bodies": [{"kind": "pillar", "section": "square", "center": [25.0, 25.0], "side": 15.0}]}
    s.update(kw)
    return s


@pytest.mark.parametrize("mutate, key", [
    (lambda s: s["domain"].update(bogus=1), "domain.bogus"),
    (lambda s: s.update(extra={}), "extra"),
    (lambda s: s["mesh"].update(size=-1.0), "mesh.size"),
    (lambda s: s["mesh"].update(size=0), "mesh.size"),
    (lambda s: s["mesh"].update(size="fine"), "mesh.size"),
    (lambda s: s["domain"].update(flow=[1.0, 0.0]), "domain.flow"),
    (lambda s: s["domain"].update(box=[50.0, -1.0, 50.0]), "domain.box[1]"),
    (lambda s: s["bodies"][0].update(side="big"), "bodies[0].side"),
    (lambda s: s["bodies"][0].update(kind="cube"), "bodies[0].kind"),
    (lambda s: s["bodies"][0].update(section="hexagon"), "bodies[0].section"),
    (lambda s: s["bodies"][0].update(radius=2.0), "bodies[0].radius"),
    (lambda s: s["bodies"][0].update(side=50.0), "bodies[0]"),          # own periodic image
    (lambda s: s["bodies"].append({"kind": "sphere", "center": [25.0, 25.0, 5.0], "radius": 1.0}),
     "bodies[1]"),                                                       # sphere inside pillar
    (lambda s: s["bodies"].append({"kind": "mesh", "file": "nope.msh"}), "bodies[1].file"),
    (lambda s: s.update(ewald={"tol": 1e-6, "images": 3}), "ewald.images"),
    (lambda s: s.update(ewald={"tol": 0.5}), "ewald.tol"),
    (lambda s: s.update(ewald={"xi": 0.0}), "ewald.xi"),
    (lambda s: s.update(quadrature={"cell_blob": -0.5}), "quadrature.cell_blob"),
    (lambda s: s.update(quadrature={"cell_reuse": -0.1}), "quadrature.cell_reuse"),
    (lambda s: s.update(quadrature={"wall_sum_tol": 0.0}), "quadrature.wall_sum_tol"),
    (lambda s: s.update(quadrature={"response_sum_tol": 1.0}), "quadrature.response_sum_tol"),
    (lambda s: s.update(quadrature={"cell_sum_tol": 0.0}), "quadrature.cell_sum_tol"),
    (lambda s: s.update(quadrature={"ewald_window": "kaiser"}), "quadrature.ewald_window"),
    (lambda s: s.update(quadrature={"remainder": "es"}), "quadrature.remainder"),
    (lambda s: s.update(quadrature={"wall_local_ratio": 1.0}), "quadrature.wall_local_ratio"),
])
def test_bad_input_names_key(mutate, key):
    s = base()
    mutate(s)
    with pytest.raises(InputError) as e:
        parse_scene(s)
    assert e.value.key == key


def test_cell_sum_tol_defaults_to_ewald_tol():
    """The cells' point sums take quadrature.cell_sum_tol when given, else ewald.tol."""
    from pbem.bem.pointsums import point_sum_tol
    s = base()
    s["ewald"] = {"tol": 1e-5}
    assert point_sum_tol(parse_scene(s)) == 1e-5
    s["quadrature"] = {"cell_sum_tol": 1e-3}
    assert point_sum_tol(parse_scene(s)) == 1e-3


def test_pillar_needs_box():
    s = base()
    del s["domain"]["box"]
    with pytest.raises(InputError) as e:
        parse_scene(s)
    assert e.value.key == "bodies[0].kind"


def test_periodic_overlap_across_the_seam():
    # two squares 15 wide at x = 2 and x = 48 in a 50 box are 4 apart through the seam: overlap
    s = base()
    s["bodies"] = [{"kind": "pillar", "section": "square", "center": [2.0, 25.0], "side": 15.0},
                   {"kind": "pillar", "section": "square", "center": [48.0, 25.0], "side": 15.0}]
    with pytest.raises(InputError) as e:
        parse_scene(s)
    assert e.value.key == "bodies[1]"
    s["bodies"][1]["center"] = [30.0, 25.0]   # 28 apart directly, 22 through the seam: free
    assert len(parse_scene(s).bodies) == 2


def test_body_may_cross_box_face():
    s = base()
    s["bodies"][0]["center"] = [0.0, 0.0]
    assert parse_scene(s).bodies[0].center == (0.0, 0.0)


def test_unbounded_scene_has_no_ewald():
    sc = parse_scene({"bodies": [{"kind": "sphere", "center": [0, 0, 0], "radius": 1.0}]})
    assert sc.box is None and sc.ewald is None and sc.flow == (1.0, 0.0, 0.0)


def test_paper_layout_is_valid_and_matches_fig1():
    for layout in ("staggered", "aligned"):
        bodies = paper_bodies(layout)
        sc = parse_scene({"domain": {"box": [175.0, 50.0, 50.0]}, "bodies": bodies})
        xs = sorted({b.center[0] for b in sc.bodies})
        # rows span x in [20, 85] with 10a gaps: 90a downstream of the third row
        assert xs[0] - 7.5 == 20.0 and xs[-1] + 7.5 == 85.0 and 175.0 - 85.0 == 90.0
        assert all(xs[i + 1] - xs[i] == 25.0 for i in range(2))
    mid = [b for b in paper_bodies("staggered") if b["name"].startswith("row2")]
    assert sorted(b["center"][1] for b in mid) == [0.0, 25.0]


def test_paper_scene_sums_the_cells_at_one_tolerance_at_both_resolutions(tmp_path):
    """The full variant's ewald.tol (1e-6, the wall operator's) does not reach the cells' own
    sums: they stay at the coarse scene's 1e-4 for either step (docs/accuracy.md's error table)."""
    from pbem.bem.pointsums import point_sum_tol
    from pbem.presets import paper_scene_toml
    from pbem.scene import load_scene

    tols = {}
    for variant in ("coarse", "full"):
        for step in ("record", "fast"):
            f = tmp_path / f"{variant}-{step}.toml"
            f.write_text(paper_scene_toml(variant=variant, step=step))
            sc = load_scene(f)
            tols[variant, step] = (point_sum_tol(sc), sc.ewald.tol)
    assert {t[0] for t in tols.values()} == {1e-4}, tols
    assert tols["full", "fast"][1] == 1e-6 and tols["coarse", "fast"][1] == 1e-4, tols
    assert load_scene(tmp_path / "full-fast.toml").quad.cell_reuse == 0.1   # the step's own keys kept


def test_override_revalidates():
    sc = parse_scene(base())
    assert override(sc, "mesh.size", 1.0).mesh_size == 1.0
    with pytest.raises(InputError) as e:
        override(sc, "mesh.size", -2.0)
    assert e.value.key == "mesh.size"
    sc2 = override(sc, "ewald.images", 3)
    assert sc2.ewald.images == 3 and sc2.ewald.tol is None


def dyn(**kw):
    s = base()
    s.update({"cells": {"radius": 1.0, "influx_rate": 1.0,
                        "place": [{"position": [5.0, 5.0, 5.0], "state": "wall"}]},
              "adhesion": {"k": 100.0, "c": 1000.0, "r_ad": 3.0, "r_det": 12.0},
              "time": {"t_end": 10.0, "dt": 0.05}, "output": {"every": 1.0}})
    s.update(kw)
    return s


@pytest.mark.parametrize("mutate, key", [
    (lambda s: s["cells"]["place"][0].update(state="stuck"), "cells.place[0].state"),
    (lambda s: s["adhesion"].update(r_det=3.0), "adhesion.r_det"),
    (lambda s: s["adhesion"].update(r_det=2.0), "adhesion.r_det"),
    (lambda s: s["adhesion"].update(k=-1.0), "adhesion.k"),
    (lambda s: s["adhesion"].update(c=-5.0), "adhesion.c"),
    (lambda s: s["time"].update(dt=0.0), "time.dt"),
    (lambda s: s["time"].update(dt=-0.1), "time.dt"),
    (lambda s: s["time"].update(scheme="rk4"), "time.scheme"),
    (lambda s: s["time"].update(tol=-0.1), "time.tol"),
    (lambda s: s["time"].update(tol="big"), "time.tol"),
    (lambda s: s["time"].update(cluster_radius=-1.0), "time.cluster_radius"),
    (lambda s: s["time"].update(cluster_radius=4.0, cluster_radius_max=3.0), "time.cluster_radius_max"),
    (lambda s: s["time"].update(scheme="implicit"), "time.scheme"),
    (lambda s: s["time"].update(local="rk4"), "time.local"),
    (lambda s: s["time"].update(cluster_margin=0.0), "time.cluster_margin"),
    (lambda s: s["time"].update(cluster_margin=1.5), "time.cluster_margin"),
    (lambda s: s["time"].update(cluster_screen="yes"), "time.cluster_screen"),
    (lambda s: s["time"].update(compression_explicit="yes"), "time.compression_explicit"),
    (lambda s: s["time"].update(scheme="ros2", compression_explicit=True), "time.compression_explicit"),
    (lambda s: s["time"].update(local_stages=1), "time.local_stages"),
    (lambda s: s["time"].update(local_stages=16.5), "time.local_stages"),
    (lambda s: s["time"].update(tracer_substeps="yes"), "time.tracer_substeps"),
    (lambda s: s["time"].update(speed_limit=0.0), "time.speed_limit"),
    (lambda s: s["time"].update(speed_limit="fast"), "time.speed_limit"),
    (lambda s: s["time"].update(scheme="ros2", tol=-1e-3), "time.tol"),
    (lambda s: s["cells"].update(contact=1e3), "cells.contact"),  # rk2: needs ros2
    (lambda s: (s["time"].update(scheme="ros2"), s["cells"].update(contact=-1.0)), "cells.contact"),
    (lambda s: (s["time"].update(scheme="ros2"), s["cells"].update(contact=1e3, contact_distance=2.5)),
     "cells.contact_distance"),
    (lambda s: (s["time"].update(scheme="ros2"), s["cells"].update(contact=1e3, contact_distance=0.0)),
     "cells.contact_distance"),
    (lambda s: s["time"].update(locate_events="yes"), "time.locate_events"),
    (lambda s: s["time"].update(swept_bonds=1), "time.swept_bonds"),
    (lambda s: s["time"].update(gain_adapt="yes"), "time.gain_adapt"),
    (lambda s: s["time"].update(gain_adapt=True, tol=0.0), "time.gain_adapt"),
    (lambda s: s["adhesion"].update(pairs="all"), "adhesion.pairs"),
    (lambda s: s["adhesion"].update(wall_capture=1), "adhesion.wall_capture"),
    (lambda s: s["cells"]["place"][0].update(position=[25.0, 25.0, 3.0]), "cells.place[0].position"),
    (lambda s: s["cells"]["place"][0].update(position=[60.0, 5.0, 5.0]), "cells.place[0].position"),
    (lambda s: s["cells"]["place"][0].update(position=[5.0, -1.0, 5.0]), "cells.place[0].position"),
    (lambda s: s["cells"]["place"][0].update(colour="red"), "cells.place[0].colour"),
    (lambda s: s["cells"].update(influx_rate=-1.0), "cells.influx_rate"),
    (lambda s: s["cells"].update(wall_adherent=10, wall_adherent_file="x.csv"),
     "cells.wall_adherent_file"),
    (lambda s: s["cells"].update(wall_adherent_file="missing.csv"), "cells.wall_adherent_file"),
    (lambda s: s["output"].update(every=0.07), "output.every"),
    (lambda s: s.pop("time"), "time"),
    (lambda s: s["time"].pop("t_end"), "time.t_end"),
])
def test_bad_dynamics_input_names_key(mutate, key):
    s = dyn()
    mutate(s)
    with pytest.raises(InputError) as e:
        parse_scene(s)
    assert e.value.key == key, str(e.value)


def test_dynamics_defaults_and_unbounded_scene():
    """A wall cell and a free cell in uniform flow, no box and no bodies, is a valid scene."""
    s = parse_scene({"cells": {"place": [{"position": [0.0, 0.0, 0.0], "state": "wall"},
                                         {"position": [2.0, 0.0, 0.0]}]},
                     "time": {"t_end": 1.0}})
    assert s.dynamic and s.box is None and not s.bodies
    assert [p.state for p in s.cells.place] == ["wall", "free"]
    assert s.time.dt == 0.05 and s.time.n_steps == 20 and s.output.every == pytest.approx(1.0)
    with pytest.raises(InputError) as e:
        parse_scene({"cells": {"influx_rate": 2.0}, "time": {"t_end": 1.0}})
    assert e.value.key == "cells.influx_rate"
