"""The error of the teach & repeat evaluation."""


class EvaluationError(ValueError):
    """A missing input or an inconsistent evaluation setting, naming the file or field."""
