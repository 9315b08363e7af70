"""Pick-and-place: one item from the source bin into the target bin.

Subtasks: ``grasp`` (reach and close on the item), ``transport`` (carry it
over the target bin), ``place`` (lower and release); success is the item
resting, released, in the target bin.

The task object is stateless (one per process serves every scene): the
scene's bins are the frozen :class:`~cortex_pick_place.scene.PickPlaceLayout`
that :meth:`PickPlace.build_scene` returns and each method reads back as
``scene.layout``. The modules: :mod:`.scene` (bins, item, seeded reset),
:mod:`.checks` (stages, progress, subtasks, outcome), :mod:`.expert` (the
scripted expert), :mod:`.failures` (injected failures, the unrecoverable
state and its fix).
"""

from __future__ import annotations

from cortex_sdk.contract import Subtask, Task, Thresholds

from cortex_pick_place import checks, failures
from cortex_pick_place import expert as scripted
from cortex_pick_place import scene as setup
from cortex_pick_place.expert import CLEARANCE_Z
from cortex_pick_place.scene import BIN_HALF, BIN_WALL, ITEM, PickPlaceLayout


class PickPlace(Task):
    name = "pick_place"
    summary = "move an item from the source bin to the target bin"
    prompts = (
        "pick up the item and place it in the target bin",
        "move the item from the left bin to the right bin",
        "put the object into the other bin",
        "transfer the item to the target container",
    )
    embodiments = ("single_ur", "dual_ur", "humanoid")
    subtasks = (
        Subtask("grasp", "reach the item and close the gripper on it"),
        Subtask("transport", "carry the item over the target bin"),
        Subtask("place", "lower the item into the target bin and release it"),
    )
    # k = 4 candidate futures, not the contract's 2: on single_ur, every validation pair of the default recipe's
    # heads (r19, r21 to r24 and s20_novel, 50000-50049, camera and simulation's poses) scored at least as
    # many successes at k = 4 as at k = 2 (docs/results/pick_place.md, session 21; rule 2 of runs/s21_rule.txt).
    # On the evaluation seeds the two traded places (r19: 0.84 vs 0.82; r25: 0.76 vs 0.88), so it was re-decided on
    # 100 fresh seeds (60090-60189, rule 4 of runs/s22_rule.txt, session 22): r25 from the camera 90/100 at k = 4,
    # 86/100 at k = 2. It stays 4.
    thresholds = Thresholds(eps={"grasp": 0.02, "transport": 0.01, "place": 0.02}, time_limit_s=40.0, k=4)
    failure_modes = failures.FAILURES

    def build_scene(self, spec, table, embodiment) -> PickPlaceLayout:
        return setup.build(spec, table, embodiment)

    def reset(self, scene, rng):
        setup.reset(scene, rng)

    def progress(self, scene):
        return checks.progress(scene)

    def subtask_index(self, scene):
        return checks.subtask_index(scene)

    def outcome(self, scene):
        return checks.outcome(scene)

    def unrecoverable(self, scene):
        return failures.unrecoverable(scene)

    def recover(self, scene, reasons, rng):
        return failures.recover(scene, reasons, rng)

    def expert(self, scene, rng, failure=None):
        self.check_failure(failure)
        return scripted.expert(scene, rng, failure)


__all__ = ["PickPlace", "PickPlaceLayout", "ITEM", "BIN_HALF", "BIN_WALL", "CLEARANCE_Z"]
