"""Simulated labellers that answer queries from the ground-truth reward (B-Pref's teacher models)."""

from teachers.factory import check_teacher, labeller_for
from teachers.scripted import (
    RECENT_EPISODES,
    RETURN_METRIC,
    TEACHERS,
    Teacher,
    TeacherModel,
    make_teacher,
    myopic_return,
    run_labeller,
    threshold_margin,
)

__all__ = [
    "RECENT_EPISODES",
    "RETURN_METRIC",
    "TEACHERS",
    "Teacher",
    "TeacherModel",
    "check_teacher",
    "labeller_for",
    "make_teacher",
    "myopic_return",
    "run_labeller",
    "threshold_margin",
]
