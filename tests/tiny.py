"""A tiny MoDem run (state input, 300 steps, one thread) for the tests that need a real run
directory; tests/test_trainer.py keeps its own (it predates this and runs at the default
thread count)."""

TINY_RUN = dict(
    task="mw-reach", obs="state", steps=300, seed_steps=100, pretrain_updates=10, demos=2,
    bc_updates=20, batch_size=16, samples=16, elites=4, iterations=1, mlp_dim=32, enc_dim=16,
    latent_dim=8, eval_every=100, eval_episodes=1, checkpoint_every=100, tensorboard=False,
    horizon_warmup=100, demo_fraction_steps=200, threads=1,
)  # fmt: skip


class Killed(BaseException):
    """Stands in for SIGKILL in the resume tests: not an Exception, so no handler in the code
    under test runs."""
