"""The tools' --set KEY=VALUE overrides on a run file's scene, shared by the step-level scripts."""
import sys

from pbem.errors import InputError
from pbem.output.runfile import scene_of
from pbem.scene import override, parse_value


def scene_with(run, sets):
    """Return the scene of run file `run` with each KEY=VALUE of `sets` applied; a bad one exits
    with one line naming it (status 2)."""
    scene = scene_of(run)
    for kv in sets:
        key, _, val = kv.partition("=")
        try:
            scene = override(scene, key, parse_value(val))
        except InputError as e:
            print(f"{kv}: {e}", file=sys.stderr)
            sys.exit(2)
    return scene
