"""The human labelling web app and the human teacher that bridges it to the pipeline (issue 12).

``serve`` runs a pipeline run whose teacher is a person; ``export`` writes its ``labels.npz`` from
the answer database; ``train_policy`` finishes a fully labelled run; ``human_columns`` gives
``clarify report`` the real-human table's columns; ``calibrate`` fits the scripted teacher to a
person's answers at controlled return differences.
"""

from clarify.label_app.calibration import calibrate
from clarify.label_app.service import HumanTeacher, export, human_columns, is_human_run, serve, train_policy

__all__ = ["HumanTeacher", "calibrate", "export", "human_columns", "is_human_run", "serve", "train_policy"]
