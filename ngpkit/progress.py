"""What a training run shows while it runs: a progress bar with the latest logged figures and the
time left in the run's budget. The Trainer reports each step and each logged record here and
prints its messages through `note`, so nothing it says breaks the bar."""

from __future__ import annotations


def format_duration(seconds: float) -> str:
    left = int(seconds)
    return f"{left // 3600}:{left // 60 % 60:02d}:{left % 60:02d}" if left >= 3600 else f"{left // 60}:{left % 60:02d}"


class TrainProgress:
    """A tqdm bar over the step limit whose postfix shows the loss, the training-batch PSNR,
    rays/s and the time left in the whole budget (steps or minutes); silent when disabled."""

    def __init__(self, total_steps: int, initial_step: int, enabled: bool = True, max_minutes: float | None = None):
        self.max_minutes = max_minutes
        self.bar = None
        if enabled:
            from tqdm import tqdm

            # tqdm's own ETA assumes the step limit; the postfix shows one from the whole budget
            self.bar = tqdm(total=total_steps, initial=initial_step, dynamic_ncols=True, desc="train",
                            bar_format="{l_bar}{bar}| {n_fmt}/{total_fmt} [{elapsed}{postfix}]")

    def logged(self, record: dict, budget_used: float, train_seconds: float) -> None:
        """A metrics record was written (train kind: loss, rays_per_s, psnr, ...)."""
        if self.bar is None:
            return
        shown = {"loss": f"{record['loss']:.4f}"}
        if "psnr" in record:
            shown["psnr"] = f"{record['psnr']:.2f}"
        eta = "?" if budget_used <= 0.0 or train_seconds <= 0.0 else format_duration(
            train_seconds * (1.0 - budget_used) / budget_used)
        shown.update({"rays/s": f"{record['rays_per_s']:,.0f}", "eta": eta})
        self.bar.set_postfix(shown, refresh=False)

    def stepped(self) -> None:
        if self.bar is not None:
            self.bar.update(1)

    def note(self, text: str) -> None:
        """A message from the run (validation, checkpoint, interruption)."""
        if self.bar is not None:
            self.bar.write(text)
        else:
            print(text, flush=True)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None
