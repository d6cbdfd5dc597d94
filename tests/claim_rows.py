"""A hand-made results table for the claims tests of the MuJoCo figures."""


def claim_rows(lines, noisy_from: int) -> list[dict]:
    """A hand-made Hopper table: each (line, final, behaviour) on trials 0 and 1 for
    iterations 0-2, its final normalised reward ``final`` (+ 0.1 on trial 1; its final
    surrogate loss J/T 1 - that, 1 before), its
    behaviour return ``behavior`` from ``noisy_from`` on (100 before, the expert's), 2 s a
    record on trial 0 and 3 s on trial 1."""
    return [
        dict(
            panel="Hopper",
            method=method,
            environment=env,
            iteration=n,
            normalized_reward=final + 0.1 * env if n == 2 else 0.0,
            surrogate_loss_rate=1.0 - final - 0.1 * env if n == 2 else 1.0,
            behaviour_return=100.0 if n < noisy_from else behavior,
            supervisor_return=100.0,
            seconds=2.0 + env,
        )
        for method, final, behavior in lines
        for env in (0, 1)
        for n in range(3)
    ]
