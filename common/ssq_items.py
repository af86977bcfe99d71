"""The Simulator Sickness Questionnaire's sixteen symptoms (Kennedy et al. 1993), in the printed
order: what the experiment asks and scores and what the headset shows are the same list, so it
lives where both services may import it."""

from __future__ import annotations

SSQ_ITEMS: tuple[str, ...] = (
    "General discomfort",
    "Fatigue",
    "Headache",
    "Eyestrain",
    "Difficulty focusing",
    "Increased salivation",
    "Sweating",
    "Nausea",
    "Difficulty concentrating",
    "Fullness of head",
    "Blurred vision",
    "Dizzy (eyes open)",
    "Dizzy (eyes closed)",
    "Vertigo",
    "Stomach awareness",
    "Burping",
)
