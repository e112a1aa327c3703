"""Queries, candidate sampling, teachers and the preference buffer."""

from clarify.feedback.buffer import PreferenceBuffer
from clarify.feedback.labels import Label
from clarify.feedback.queries import FIRST, NO_COP, SECOND, sample_queries
from clarify.feedback.teacher import ScriptedTeacher

__all__ = ["FIRST", "SECOND", "NO_COP", "Label", "PreferenceBuffer", "ScriptedTeacher", "sample_queries"]
