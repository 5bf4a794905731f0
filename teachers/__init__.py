"""Simulated labellers that answer queries from the ground-truth reward (B-Pref's teacher models)."""

from teachers.factory import check_teacher, crowd_teachers, labeller_for, parse_crowd_member
from teachers.scripted import (
    RECENT_EPISODES,
    RETURN_METRIC,
    TEACHERS,
    Teacher,
    TeacherModel,
    answer_one,
    make_teacher,
    myopic_return,
    run_crowd,
    run_labeller,
    threshold_margin,
)

__all__ = [
    "RECENT_EPISODES",
    "RETURN_METRIC",
    "TEACHERS",
    "Teacher",
    "TeacherModel",
    "answer_one",
    "check_teacher",
    "crowd_teachers",
    "labeller_for",
    "make_teacher",
    "myopic_return",
    "parse_crowd_member",
    "run_crowd",
    "run_labeller",
    "threshold_margin",
]
