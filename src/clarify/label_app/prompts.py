"""What the labelling page tells a person about each task.

dial-turn, hammer and walker-walk are the paper's own prompts (Appendix "Human Experiments",
"Prompts given to human labelers"), word for word; the other tasks follow the same pattern, their
steps ranking the terms of the task's reward in the order the reward weighs them.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

from clarify.tasks import get_task


@dataclass(frozen=True)
class Prompt:
    purpose: str
    steps: tuple[str, ...]

    def to_dict(self) -> dict:
        return asdict(self)


PROMPTS: dict[str, Prompt] = {
    # The paper's three prompts.
    "dial-turn": Prompt(
        "In this task, you will be comparing two segments of a robotic arm trying to turn a dial. Your goal is to "
        "evaluate which segment performs better in achieving the task's objectives.",
        (
            "First, choose the segment where the robot's arm reaches the dial more accurately (the reach component).",
            "If the reach performance is the same in both segments, then choose the one where the robot's gripper is "
            "closed more appropriately (the gripper closed component).",
            "If both reach and gripper closure are equal, choose the segment that has the robot's arm placed closer to "
            "the target position (the in-place component).",
        ),
    ),
    "hammer": Prompt(
        "In this task, you will be comparing two segments where a robotic arm is hammering a nail. The aim is to "
        "evaluate which segment results in a better execution of the hammering process.",
        (
            "First, choose the segment where the hammerhead is in a better position and the nail is properly hit "
            "(the in-place component).",
            "If the hammerhead positioning is similar in both segments, choose the one where the robot is better "
            "holding the hammer and the nail (the grab component).",
            "If both the hammerhead position and grasping are the same, select the segment where the orientation of "
            "the hammer is more suitable (the quaternion component).",
        ),
    ),
    "walker-walk": Prompt(
        "In this task, you will compare two segments where a bipedal robot is attempting to walk. Your goal is to "
        "determine which segment shows better walking performance.",
        (
            "First, choose the segment where the robot stands more stably (the standing reward).",
            "If both segments have the same stability, choose the one where the robot moves faster or more smoothly "
            "(the move reward).",
            "If both standing and moving are comparable, select the segment where the robot maintains a better "
            "upright posture (the upright reward).",
        ),
    ),
    # Ours, in the same form.
    "box-close": Prompt(
        "In this task, you will compare two segments of a robotic arm trying to put the lid on a box. Your goal is to "
        "determine which segment brings the lid closer to closing the box.",
        (
            "First, choose the segment where the lid ends up closer to its place on the box (the placing component).",
            "If the lid's position is similar, choose the one where the robot holds the lid's handle more firmly "
            "(the grab component).",
            "If both are equal, choose the segment where the arm reaches the handle more directly (the reach "
            "component).",
        ),
    ),
    "drawer-open": Prompt(
        "In this task, you will compare two segments of a robotic arm trying to open a drawer. Your goal is to "
        "determine which segment opens the drawer further.",
        (
            "First, choose the segment where the drawer is pulled further open (the opening component).",
            "If the drawer is opened equally, choose the one where the gripper reaches the drawer handle more "
            "accurately (the reach component).",
        ),
    ),
    "handle-pull-side": Prompt(
        "In this task, you will compare two segments of a robotic arm trying to pull a handle up from the side. Your "
        "goal is to determine which segment raises the handle further.",
        (
            "First, choose the segment where the handle is raised closer to its target height (the in-place "
            "component).",
            "If the handle's height is similar, choose the one where the robot grips the handle better (the grab "
            "component).",
        ),
    ),
    "peg-insert-side": Prompt(
        "In this task, you will compare two segments of a robotic arm trying to insert a peg into a hole from the "
        "side. Your goal is to determine which segment gets the peg further into the hole.",
        (
            "First, choose the segment where the peg is closer to (or deeper in) the hole (the in-place component).",
            "If the peg's position is similar, choose the one where the robot holds the peg better (the grab "
            "component).",
            "If both are equal, choose the segment where the peg is lined up with the hole more accurately.",
        ),
    ),
    "sweep-into": Prompt(
        "In this task, you will compare two segments of a robotic arm trying to sweep a puck into a hole. Your goal "
        "is to determine which segment brings the puck closer to the hole.",
        (
            "First, choose the segment where the puck ends up closer to the hole (the in-place component).",
            "If the puck's position is similar, choose the one where the robot controls the puck better (the grab "
            "component).",
        ),
    ),
    "cheetah-run": Prompt(
        "In this task, you will compare two segments where a two-legged cheetah robot is trying to run forward. Your "
        "goal is to determine which segment shows faster running.",
        (
            "Choose the segment where the robot moves forward faster (the run reward is its forward speed, up to "
            "10 m/s).",
            "If both move at a similar speed, choose the one that runs more steadily without flipping over.",
        ),
    ),
}
GENERIC = Prompt(
    "In this task, you will compare two segments of a robot trying to complete a task. Your goal is to determine "
    "which segment makes more progress towards the task's goal.",
    ("Choose the segment that gets closer to achieving the task.",),
)
ANSWER_GUIDE = ("Press ← (or 1) if the left segment is better, → (or 2) if the right one is, and space (or 3) when "
                "you cannot tell them apart. Backspace (or U) undoes your last answer.")


def prompt_for(task: str) -> dict:
    """The page's instructions for ``task``: {"task", "purpose", "steps", "keys"}."""
    name = get_task(task).name
    return {"task": name, **PROMPTS.get(name, GENERIC).to_dict(), "keys": ANSWER_GUIDE}
