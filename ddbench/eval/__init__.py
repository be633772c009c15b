"""Closed-loop runner, prediction evaluation, metrics, the task matrix, executors and the result store."""
