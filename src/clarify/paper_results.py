"""The CLARIFY paper's reported numbers (ICML 2025), for ``clarify report --paper``.

Transcribed from ``paper/clarify-icml2025.tex``: Table 1 (``tab:main_results``: success rate in % on
Metaworld, episodic return on DMControl; mean and std over 6 seeds of the last 5 evaluations),
Table 2 (``tab:sample_efficiency``), Table 3 (``tab:skip_ratio``: clarity ratio in %), Table 4
(``tab:reject_sampling``) and Table 6 (``tab:component_analysis``). Method names are this project's
(the paper's "IQL" row is ``iql-gt``, trained on the true reward, so it has no skip rate).
"""

from __future__ import annotations

Stat = tuple[float, float]
"""(mean, std) as printed in the paper."""

TABLE1_METHODS = ("iql-gt", "mr", "oprl", "pt", "oppo", "lire", "clarify")
"""Table 1's rows in the paper's order (the order of every table's rows)."""

TABLE1: dict[float | None, dict[str, dict[str, Stat]]] = {
    None: {
        "iql-gt": {
            "box-close": (94.90, 1.42), "dial-turn": (76.50, 1.73), "drawer-open": (98.60, 0.45),
            "handle-pull-side": (99.30, 0.59), "hammer": (72.00, 2.35), "peg-insert-side": (88.40, 1.30),
            "sweep-into": (79.40, 1.91), "cheetah-run": (607.46, 8.13), "walker-walk": (830.15, 20.08),
        },
    },
    0.5: {
        "mr": {
            "box-close": (0.26, 0.02), "dial-turn": (14.46, 5.27), "drawer-open": (50.47, 6.24),
            "handle-pull-side": (79.73, 12.19), "hammer": (0.14, 0.08), "peg-insert-side": (9.23, 2.03),
            "sweep-into": (23.25, 9.67), "cheetah-run": (205.04, 50.53), "walker-walk": (322.93, 161.07),
        },
        "oprl": {
            "box-close": (8.25, 3.16), "dial-turn": (57.33, 25.02), "drawer-open": (72.67, 2.87),
            "handle-pull-side": (83.92, 7.98), "hammer": (14.80, 5.27), "peg-insert-side": (22.00, 4.64),
            "sweep-into": (61.00, 7.52), "cheetah-run": (531.96, 48.75), "walker-walk": (646.40, 51.35),
        },
        "pt": {
            "box-close": (0.15, 0.20), "dial-turn": (30.54, 7.24), "drawer-open": (61.64, 10.07),
            "handle-pull-side": (89.75, 6.07), "hammer": (0.11, 0.10), "peg-insert-side": (10.20, 2.94),
            "sweep-into": (46.35, 3.35), "cheetah-run": (384.59, 99.26), "walker-walk": (599.43, 39.42),
        },
        "oppo": {
            "box-close": (0.56, 0.79), "dial-turn": (13.06, 12.74), "drawer-open": (11.67, 6.24),
            "handle-pull-side": (0.56, 0.79), "hammer": (2.78, 4.78), "peg-insert-side": (0.00, 0.00),
            "sweep-into": (15.56, 11.57), "cheetah-run": (346.01, 127.78), "walker-walk": (311.27, 42.73),
        },
        "lire": {
            "box-close": (3.60, 0.69), "dial-turn": (46.20, 6.75), "drawer-open": (63.47, 10.38),
            "handle-pull-side": (52.07, 33.58), "hammer": (16.20, 13.37), "peg-insert-side": (21.60, 4.00),
            "sweep-into": (57.47, 2.74), "cheetah-run": (553.61, 43.16), "walker-walk": (789.18, 28.77),
        },
        "clarify": {
            "box-close": (29.40, 16.27), "dial-turn": (77.50, 7.37), "drawer-open": (83.50, 7.40),
            "handle-pull-side": (95.00, 1.22), "hammer": (26.75, 11.26), "peg-insert-side": (24.25, 6.65),
            "sweep-into": (68.00, 7.13), "cheetah-run": (617.31, 14.43), "walker-walk": (796.34, 12.87),
        },
    },
    0.7: {
        "mr": {
            "box-close": (0.20, 0.11), "dial-turn": (16.57, 8.22), "drawer-open": (45.51, 10.25),
            "handle-pull-side": (74.82, 17.10), "hammer": (0.06, 0.09), "peg-insert-side": (5.21, 2.63),
            "sweep-into": (17.22, 6.05), "cheetah-run": (234.77, 81.40), "walker-walk": (306.39, 134.72),
        },
        "oprl": {
            "box-close": (7.40, 6.97), "dial-turn": (63.40, 9.46), "drawer-open": (46.50, 18.83),
            "handle-pull-side": (84.00, 7.11), "hammer": (5.00, 2.28), "peg-insert-side": (23.75, 5.36),
            "sweep-into": (52.00, 9.33), "cheetah-run": (513.94, 55.45), "walker-walk": (664.16, 89.47),
        },
        "pt": {
            "box-close": (0.18, 0.18), "dial-turn": (25.64, 7.40), "drawer-open": (64.72, 18.44),
            "handle-pull-side": (74.94, 12.56), "hammer": (0.09, 0.05), "peg-insert-side": (8.21, 4.07),
            "sweep-into": (28.52, 6.67), "cheetah-run": (429.19, 44.92), "walker-walk": (647.68, 38.53),
        },
        "oppo": {
            "box-close": (0.56, 0.79), "dial-turn": (2.78, 2.83), "drawer-open": (11.67, 6.24),
            "handle-pull-side": (0.56, 0.79), "hammer": (4.44, 6.29), "peg-insert-side": (0.00, 0.00),
            "sweep-into": (15.56, 11.57), "cheetah-run": (355.69, 59.35), "walker-walk": (304.19, 16.25),
        },
        "lire": {
            "box-close": (7.67, 16.79), "dial-turn": (38.40, 8.52), "drawer-open": (39.10, 6.78),
            "handle-pull-side": (50.60, 31.59), "hammer": (14.25, 7.30), "peg-insert-side": (23.40, 3.40),
            "sweep-into": (56.00, 6.40), "cheetah-run": (514.75, 10.02), "walker-walk": (795.02, 22.80),
        },
        "clarify": {
            "box-close": (17.50, 6.87), "dial-turn": (79.40, 3.83), "drawer-open": (78.60, 10.52),
            "handle-pull-side": (95.00, 1.10), "hammer": (28.75, 15.58), "peg-insert-side": (23.00, 1.22),
            "sweep-into": (59.67, 10.09), "cheetah-run": (593.24, 22.75), "walker-walk": (816.54, 11.08),
        },
    },
}
"""Table 1: skip rate (None for IQL on the true reward) -> method -> task -> (mean, std)."""

TABLE2: dict[str, dict[str, dict[int, Stat]]] = {
    # skip rate 0.5; number of queries N_total -> (mean, std) success rate in %
    "dial-turn": {
        "clarify": {100: (59.50, 4.67), 500: (77.25, 6.87), 1000: (77.50, 3.01), 2000: (77.80, 6.10)},
        "mr": {100: (49.50, 10.16), 500: (50.50, 5.98), 1000: (57.33, 5.02), 2000: (59.00, 5.72)},
    },
    "sweep-into": {
        "clarify": {100: (54.00, 2.16), 500: (68.67, 1.70), 1000: (68.00, 3.19), 2000: (68.75, 1.48)},
        "mr": {100: (49.67, 4.03), 500: (56.67, 4.03), 1000: (61.00, 7.52), 2000: (63.25, 6.02)},
    },
}
"""Table 2: task -> method -> budget -> (mean, std), skip rate 0.5."""

TABLE2_NOTES: dict[str, str] = {
    "mr": "The paper's MR at 1,000 queries (dial-turn 57.33 ± 5.02, sweep-into 61.00 ± 7.52) is Table 1's "
    "OPRL row (57.33 ± 25.02, 61.00 ± 7.52), not its MR row (14.46 ± 5.27, 23.25 ± 9.67), although both "
    "tables are at skip rate 0.5 and 1,000 queries: the paper contradicts itself (docs/fidelity.md).",
}
"""Table 2: method -> a caveat on the paper's numbers for it, printed with them by ``clarify report --paper``."""

TABLE3: dict[str, dict[str, float]] = {
    # skip rate 0.5; percent of labelled queries the teacher answered (no std in the paper)
    "clarify": {"dial-turn": 76.33, "hammer": 62.67, "sweep-into": 68.67, "walker-walk": 46.86},
    "mr": {"dial-turn": 46.95, "hammer": 50.33, "sweep-into": 36.67, "walker-walk": 36.28},
    "oprl": {"dial-turn": 31.67, "hammer": 12.67, "sweep-into": 25.60, "walker-walk": 15.64},
    "pt": {"dial-turn": 43.90, "hammer": 49.33, "sweep-into": 31.67, "walker-walk": 37.90},
}
"""Table 3: method -> task -> clarity ratio in %, skip rate 0.5."""

TABLE4: dict[str, dict[str, Stat]] = {
    "rejection": {"dial-turn": (77.50, 3.01), "sweep-into": (68.00, 3.19)},
    "density": {"dial-turn": (61.33, 5.31), "sweep-into": (48.60, 10.74)},
}
"""Table 4: CLARIFY's selector (rejection sampling, or the rho_clr-density ablation) -> task -> (mean, std)."""

TABLE6: dict[tuple[bool, bool], dict[str, Stat]] = {
    (False, False): {"dial-turn": (63.20, 4.79), "sweep-into": (40.00, 11.29)},
    (True, False): {"dial-turn": (69.00, 11.20), "sweep-into": (52.80, 17.01)},
    (False, True): {"dial-turn": (71.25, 8.81), "sweep-into": (62.20, 4.92)},
    (True, True): {"dial-turn": (77.50, 3.01), "sweep-into": (68.00, 3.19)},
}
"""Table 6: (L_amb on, L_quad on) -> task -> (mean, std), skip rate 0.5."""

TABLE5_HUMAN: dict[str, dict[str, Stat]] = {
    # walker-walk, real human labelers, 3 seeds, 100 labels per run, M = 20 (not a sweep: needs people)
    "clarify": {"return": (420.75, 52.02), "clarity_ratio": (63.33, 8.50), "accuracy": (87.08, 9.15)},
    "oprl": {"return": (265.91, 33.57), "clarity_ratio": (53.33, 6.24), "accuracy": (66.67, 4.71)},
}
"""Table 5: walker-walk with human labels (for reference only)."""
