"""Scene parsing and validation: every bad input names its key (exact properties)."""

import pytest

from pbem.errors import InputError
from pbem.scene import paper_bodies, parse_scene, override, _check_overlaps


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
])
def test_bad_input_names_key(mutate, key):
    s = base()
    mutate(s)
    with pytest.raises(InputError) as e:
        parse_scene(s)
    assert e.value.key == key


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


def test_override_revalidates():
    sc = parse_scene(base())
    assert override(sc, "mesh.size", 1.0).mesh_size == 1.0
    with pytest.raises(InputError) as e:
        override(sc, "mesh.size", -2.0)
    assert e.value.key == "mesh.size"
    sc2 = override(sc, "ewald.images", 3)
    assert sc2.ewald.images == 3 and sc2.ewald.tol is None
