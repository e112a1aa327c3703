"""Queries, candidate sampling, teachers and the preference buffer."""

from clarify.feedback.buffer import PreferenceBuffer
from clarify.feedback.labels import Label
from clarify.feedback.queries import sample_queries
from clarify.feedback.teacher import ScriptedTeacher

__all__ = ["Label", "PreferenceBuffer", "ScriptedTeacher", "sample_queries"]
