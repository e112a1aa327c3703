"""Queries, candidate sampling, teachers and the preference buffer."""

from clarify.feedback.buffer import PreferenceBuffer, load_labels
from clarify.feedback.labels import Label
from clarify.feedback.queries import sample_queries
from clarify.feedback.teacher import ScriptedTeacher

__all__ = ["Label", "PreferenceBuffer", "ScriptedTeacher", "load_labels", "sample_queries"]
