"""The progress display of ``Client.watch``: one tqdm bar per stage (jobs finished / planned),
or, without tqdm or when disabled, one line per change of the counts (as the CLI prints when
stderr is not a terminal)."""

from __future__ import annotations

from typing import Dict

from .models import StudyStatus

STAGE_NAMES = {
    "train": "train candidates",
    "aux": "auxiliary models",
    "stage1": "stage 1",
    "stage2": "stage 2",
    "extra": "extra estimators",
    "truth": "ground truth",
}


class StageBars:
    """Draws a study's stages; ``update`` with each new status, ``close`` at the end."""

    def __init__(self, enabled: bool = True, file=None):
        self.file = file
        self.bars: Dict[str, object] = {}
        self.last_line = ""
        self.tqdm = None
        if enabled:
            try:
                from tqdm.auto import tqdm

                self.tqdm = tqdm
            except ImportError:
                self.tqdm = None

    def update(self, status: StudyStatus) -> None:
        if self.tqdm is not None:
            for sp in status.stages:
                bar = self.bars.get(sp.stage)
                if bar is None:
                    bar = self.tqdm(total=sp.total, desc=f"{STAGE_NAMES.get(sp.stage, sp.stage):>17}", unit="job", file=self.file)
                    self.bars[sp.stage] = bar
                bar.total = sp.total
                bar.n = sp.finished
                running = sp.by_state.get("running", 0)
                retry = sp.by_state.get("retryable", 0)
                bar.set_postfix_str(f"{running} running" + (f", {retry} retrying" if retry else ""), refresh=False)
                bar.refresh()
        else:
            line = ", ".join(f"{STAGE_NAMES.get(sp.stage, sp.stage)} {sp.finished}/{sp.total}" for sp in status.stages)
            if line != self.last_line and self.file is not None:
                print(f"study {status.id}: {line}", file=self.file)
                self.last_line = line
        if status.state != "running" and self.file is not None:
            self.close()
            msg = f"study {status.id} {status.state}"
            if status.error:
                msg += f": {status.error}"
            print(msg, file=self.file)

    def close(self) -> None:
        for bar in self.bars.values():
            bar.close()
        self.bars = {}
