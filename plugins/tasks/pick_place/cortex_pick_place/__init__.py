"""Pick-and-place: one item from the source bin into the target bin.

Stages and credit (monotone over a trial, kept in ``scene.task_state``):
``grasped`` (1/3: both fingers on the item and the item lifted 3 cm off the
source-bin floor), ``transported`` (2/3: held above the target bin) and
``placed`` (1: resting inside the target bin, released). Success is
``placed``.

Subtasks: ``grasp`` (reach and close on the item), ``transport`` (carry it
over the target bin), ``place`` (lower and release).

Progress in [0, 1] is dense: distance of the gripper to the item before the
grasp, distance of the item to the target bin while held, 1 when placed.

Unrecoverable: the item off the table (fell to the floor or beyond the
table's edge); the minimum fix puts it back into the source bin.
"""

from __future__ import annotations

import numpy as np

from cortex_sdk.contract import Outcome, Subtask, Task, Thresholds
from cortex_sdk.control.rotations import yaw_quat
from cortex_sdk.sim.expert import (
    PICK_PLACE_FAILURES,
    WaypointExpert,
    object_yaw,
    park_positions,
    pick_place_moves,
    pick_place_perturbation,
    grasp_height,
    pregrasp_command,
)
from cortex_sdk.sim.objects import ItemSpec, add_bin, add_item, set_free_pose

ITEM = ItemSpec(name="item", shape="box", size=(0.025, 0.02, 0.03), mass=0.12, rgba=(0.85, 0.25, 0.2, 1.0))
BIN_HALF = (0.09, 0.09)
BIN_WALL = 0.05
CLEARANCE_Z = 0.17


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
    thresholds = Thresholds(
        eps={"grasp": 0.02, "transport": 0.01, "place": 0.02},
        risk_weight=1.0, completion_weight=0.5, k=2, wm_horizon=5, time_limit_s=40.0, deadlock_s=10.0,
    )
    failure_modes = PICK_PLACE_FAILURES

    # ------------------------------------------------------------------ scene

    def build_scene(self, spec, table, embodiment):
        cy = table.center[1]
        # Bins 0.4 m apart, closer for a short-reach robot (the carrying arm must reach both).
        ws = embodiment.limits.workspace
        dy = max(BIN_HALF[1] + 0.015, min(0.2, table.half_size[1] - BIN_HALF[1] - 0.03, 0.45 * (ws.upper[0] - ws.lower[0])))
        self.source = add_bin(spec, "source_bin", (table.center[0], cy + dy), table.top_z, BIN_HALF, BIN_WALL,
                              rgba=(0.3, 0.45, 0.65, 1))
        self.target = add_bin(spec, "target_bin", (table.center[0], cy - dy), table.top_z, BIN_HALF, BIN_WALL,
                              rgba=(0.35, 0.6, 0.35, 1))
        self.table = table
        add_item(spec, ITEM, [*self.source.center[:2], self.source.center[2] + ITEM.half_height])

    def reset(self, scene, rng):
        xy = self.source.random_xy(rng, margin=0.045)
        yaw = rng.uniform(-np.pi / 2, np.pi / 2)
        quat = yaw_quat(yaw)
        set_free_pose(scene.model, scene.data, ITEM.name, [*xy, self.source.center[2] + ITEM.half_height + 0.002], quat)
        scene.task_state.update(best=0)

    # ------------------------------------------------------------------ state

    def _item(self, scene) -> np.ndarray:
        return scene.data.body(ITEM.name).xpos.copy()

    def _stage(self, scene) -> int:
        """0 free, 1 grasped and lifted, 2 held over the target bin, 3 placed; updates the best stage."""
        p = self._item(scene)
        held = scene.held(ITEM.name)
        lifted = p[2] > self.source.center[2] + ITEM.half_height + 0.03
        if not held and self.target.contains(p, margin=0.005) and scene.at_rest(ITEM.name):
            stage = 3
        elif held and lifted and self.target.contains([p[0], p[1], self.target.center[2]]):
            stage = 2
        elif held and lifted:
            stage = 1
        else:
            stage = 0
        scene.task_state["best"] = max(scene.task_state.get("best", 0), stage)
        return stage

    def progress(self, scene):
        stage = self._stage(scene)
        p = self._item(scene)
        if stage == 3:
            return 1.0
        if stage >= 1:
            d = np.linalg.norm(p[:2] - self.target.center[:2])
            d0 = np.linalg.norm(self.source.center[:2] - self.target.center[:2])
            return float(0.4 + 0.5 * np.clip(1 - d / d0, 0, 1))
        ee = scene.ee_poses()[:, :3, 3]
        d = float(np.min(np.linalg.norm(ee - p, axis=1)))
        return float(0.35 * np.clip(1 - d / 0.5, 0, 1))

    def subtask_index(self, scene):
        stage = self._stage(scene)
        return {0: 0, 1: 1, 2: 2, 3: 2}[stage]

    def outcome(self, scene):
        stage = self._stage(scene)
        best = scene.task_state["best"]
        if stage == 3:
            return Outcome(success=True, credit=1.0, detail="placed")
        return Outcome(success=False, credit=min(best, 2) / 3,
                       detail=["not grasped", "grasped", "transported", "transported"][best])

    def unrecoverable(self, scene):
        p = self._item(scene)
        t = self.table
        off = t.off_table(p)
        return ["the item fell off the table"] if off else []

    def recover(self, scene, reasons, rng):
        self.reset(scene, rng)
        return "put the item back into the source bin"

    # ------------------------------------------------------------------ expert

    def expert(self, scene, rng, failure=None):
        n_arms = len(scene.embodiment.arms)
        if failure is not None and failure not in self.failure_modes:
            raise ValueError(f"unknown failure mode {failure!r}; choose from {self.failure_modes}")

        def plan():
            while True:
                p = self._item(scene)
                yaw = object_yaw(scene, ITEM.name)
                ee = scene.ee_poses()[:, :3, 3]
                arm = int(np.argmin(np.linalg.norm(ee[:, :2] - p[:2], axis=1)))
                place = self.target.center + [0, 0, ITEM.half_height + 0.015]
                perturb = (pick_place_perturbation(failure, rng, self.source.center + [0, 0, ITEM.half_height + 0.015])
                           if failure else None)
                gripper = scene.embodiment.arms[arm].gripper
                grasp = p.copy()
                grasp[2] = grasp_height(max(p[2], self.source.center[2] + ITEM.half_height), self.source.center[2],
                                        gripper.tip_depth if gripper else 0.0)
                pre = pregrasp_command(ITEM.grasp_width, gripper.stroke) if gripper else 0.0
                yield from pick_place_moves(arm, n_arms, grasp, yaw, place, CLEARANCE_Z + self.table.top_z,
                                            perturb, pregrasp=pre,
                                            park=park_positions(scene.home_ee_poses()[:, :3, 3], arm,
                                                                scene.embodiment.limits.workspace))
                if self.target.contains(self._item(scene), margin=0.005):
                    return

        return WaypointExpert(plan, n_arms=n_arms, control_dt=scene.config.control_dt)
