"""``pneujax check-bench`` (being written)."""


def add_parser(sub) -> None:
    """Not registered yet."""
