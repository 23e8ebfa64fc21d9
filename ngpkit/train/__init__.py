"""One generic training loop for every task (NeRF, Instant-NGP, image, SDF).

A task owns its model and data and answers a small protocol (`ngpkit.tasks.protocol.Task`); the
`Trainer` owns the loop: steps, limits, checkpoints (atomic), exact resume (same step, optimizer
state and RNG), interruptions and the data-parallel agreement between workers. Its collaborators
each do one job:

- `optimizer`: Adam over the task's parameter groups, the learning rate of each step;
- `random_state.RunRandom`: the random streams, seeded once per session;
- `metrics_log.MetricsLog`: RUN/metrics.jsonl and TensorBoard;
- `schedule`: when to validate and save between steps;
- `signals.StopSignals`: what Ctrl-C and SIGTERM do;
- `ngpkit.clock.TimeBudget`: `--max-minutes` against the run clock (wall seconds of the whole
  run, every session's loading, training, validation and saves, the viewer's pause excluded);
- `ngpkit.progress.TrainProgress`: the bar or the plain progress lines.
"""

from ngpkit.train.trainer import Trainer

__all__ = ["Trainer"]
