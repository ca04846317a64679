"""put_books_on_bookshelf (group B): put the first n books on the bookshelf's top shelf.

RLBench's geometry was not found; our design: a bookshelf 50 cm wide, 11 cm deep, with a
bottom and a top compartment (the top one from 17 to 37 cm), open at the front; three books
(15 x 10 x 3 cm, 0.2 kg) standing upright on the table beside it. Variations: n = 1, 2, 3.
Success: books 1..n each inside the top compartment. Expert, per book: grasp its spine ->
lift -> carry it in front of its slot -> insert it upright -> open.

Shelf frame: origin on the table at the middle of the shelf's front, x into the shelf
(away from the robot), z up.
"""

from __future__ import annotations

import numpy as np
import sapien
import torch
from scipy.spatial.transform import Rotation

from harness.planner import reach_margin
from tasks import build, expert
from tasks.base import RigTask
from tasks.registry import register_task

# Front approach pitched 30 degrees down, fingers closing across the book's thickness (y).
FRONT_GRASP = build.front_grasp(np.deg2rad(30.0))
COUNT_WORDS = ("one book", "two books", "three books")
BOOK_COLORS = ((0.7, 0.1, 0.1), (0.1, 0.3, 0.7), (0.1, 0.55, 0.2))


@register_task
class PutBooksOnBookshelf(RigTask):
    NAME = "put_books_on_bookshelf"
    GROUP = "B"
    VARIATIONS = tuple(
        (f"put {w} on the bookshelf", f"place {w} on the top shelf", f"pick up {w} and put them on the top shelf of the bookshelf")
        for w in COUNT_WORDS
    )
    CONTROL_STEP_BUDGET = 1500
    MACRO_STEP_BUDGET = 39  # 1.5 x the most keyframes in 10 expert demos

    SHELF_W, SHELF_D, BOARD = 0.50, 0.11, 0.01  # m
    TOP_FLOOR, TOP_CEIL = 0.17, 0.37  # m, the top compartment's floor and ceiling
    BOOK_HALF = (0.05, 0.015, 0.075)  # m: depth (x), thickness (y), height (z) when standing
    BOOK_MASS = 0.2  # kg
    SLOT_SPACING = 0.09  # m between book slots on the top shelf
    GRASP_FROM_SPINE = 0.022  # m, TCP behind the spine
    GRASP_Z = 0.095  # m above the book's bottom

    def _load_scene(self, options: dict):
        super()._load_scene(options)
        b = self.scene.create_actor_builder()
        wood = build.material((0.5, 0.35, 0.2))
        w, d, t = self.SHELF_W, self.SHELF_D, self.BOARD
        boards = [((d / 2, w / 2, t / 2), [d / 2, 0, z]) for z in (t / 2, self.TOP_FLOOR - t / 2, self.TOP_CEIL + t / 2)]
        boards += [((d / 2, t / 2, (self.TOP_CEIL + t) / 2), [d / 2, y, (self.TOP_CEIL + t) / 2]) for y in (-w / 2 - t / 2, w / 2 + t / 2)]
        boards += [((t / 2, w / 2 + t, (self.TOP_CEIL + t) / 2), [d + t / 2, 0, (self.TOP_CEIL + t) / 2])]  # back
        build.add_boxes(b, boards, wood)
        b.initial_pose = sapien.Pose()
        self.shelf = b.build_kinematic(name="bookshelf")
        self.books = [
            build.box_actor(self.scene, f"book_{i}", self.BOOK_HALF, BOOK_COLORS[i], mass=self.BOOK_MASS, friction=1.0,
                            pose=sapien.Pose(p=[-1.0, i * 0.1, 0.1]))
            for i in range(3)
        ]

    def _initialize_episode(self, env_idx: torch.Tensor, options: dict):
        super()._initialize_episode(env_idx, options)
        rng = self.rng
        self.n_books = self.variation + 1
        self.frame = sapien.Pose(p=[rng.uniform(0.20, 0.24), rng.uniform(-0.08, 0.02), 0.0],
                                 q=build.yaw_quat(rng.uniform(-np.deg2rad(8), np.deg2rad(8))))
        self.shelf.set_pose(self.frame)
        # books standing in a row on the robot's left, spine towards the robot
        x0, y0 = rng.uniform(-0.18, -0.14), rng.uniform(0.30, 0.33)
        for i, book in enumerate(self.books):
            local = [x0, y0 + 0.08 * i, self.BOOK_HALF[2] + 0.001]
            book.set_pose(self.frame * sapien.Pose(p=local))
            book.set_linear_velocity(torch.zeros(1, 3))
            book.set_angular_velocity(torch.zeros(1, 3))

    def _local(self, actor) -> np.ndarray:
        p = actor.pose
        return np.asarray((self.frame.inv() * sapien.Pose(p=p.p[0].cpu().numpy(), q=p.q[0].cpu().numpy())).p, dtype=float)

    def on_top_shelf(self, i: int) -> bool:
        x, y, z = self._local(self.books[i])
        return bool(0.0 < x < self.SHELF_D and abs(y) < self.SHELF_W / 2 and self.TOP_FLOOR < z < self.TOP_CEIL)

    def evaluate(self):
        ok = all(self.on_top_shelf(i) for i in range(self.n_books))
        return {"success": torch.tensor([ok])}

    def failure_detail(self) -> str:
        placed = [i for i in range(self.n_books) if self.on_top_shelf(i)]
        return f"books on the top shelf: {placed} of the first {self.n_books}"

    def expert(self):
        rolls = [FRONT_GRASP, FRONT_GRASP * Rotation.from_euler("z", np.pi)]
        for i in range(self.n_books):
            c = self._local(self.books[i])
            bottom = c[2] - self.BOOK_HALF[2]
            grasp = np.array([c[0] - self.BOOK_HALF[0] + self.GRASP_FROM_SPINE, c[1], bottom + self.GRASP_Z])
            # the hand rolled either way holds the book alike: take the one reached best
            hand = max(rolls, key=lambda r: reach_margin(self, build.pose_to_world(self.frame, grasp, r)))
            to_world = lambda p, hand=hand: build.pose_to_world(self.frame, p, hand)  # noqa: E731
            yield expert.Grip(1.0, steps=3)
            yield expert.Plan(to_world(grasp + [-0.13, 0.0, 0.04]))  # well clear of the standing books
            yield expert.Line(to_world(grasp), speed=expert.CONTACT_SPEED)
            yield expert.Grip(0.0)
            yield expert.Line(to_world(grasp + [0.0, 0.0, 0.05]))
            # the slot: the book's back near the shelf's back, standing on the top floor
            slot_y = (1 - i) * self.SLOT_SPACING
            inserted = np.array([self.SHELF_D - 2 * self.BOOK_HALF[0] - 0.004 + self.GRASP_FROM_SPINE, slot_y,
                                 self.TOP_FLOOR + self.GRASP_Z + 0.012])
            yield expert.Line(to_world(inserted + [-0.14, 0.0, 0.0]))
            yield expert.Line(to_world(inserted), speed=expert.CONTACT_SPEED)
            yield expert.Line(to_world(inserted - [0.0, 0.0, 0.01]), speed=expert.CONTACT_SPEED)
            yield expert.Grip(1.0)
            yield expert.Line(to_world(inserted + [-0.12, 0.0, 0.0]))
