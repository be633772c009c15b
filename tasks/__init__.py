"""The built-in task files (``*.toml``), installed as the package ``ddbench.tasks``: pyproject.toml maps this
folder there, so a wheel and a source checkout find them the same way (:func:`ddbench.eval.task.builtin_tasks_dir`)."""
