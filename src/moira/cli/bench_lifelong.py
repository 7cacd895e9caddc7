"""`moira bench lifelong`: placeholder replaced below."""


def bench_lifelong() -> None:
    """Lifelong benchmark."""
