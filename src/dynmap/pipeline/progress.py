"""The progress bar every long command shows (rich): one layout, different fields."""

from __future__ import annotations

from pathlib import Path

# the rate column of the per-scan commands (their tasks carry a float field "rate")
SCANS_PER_S = "{task.fields[rate]:.1f} scans/s"
#: columns of the bar itself, and the most a text field (a rate) takes
BAR_WIDTH = 24
FIELD_WIDTH = 14


def short_label(path) -> str:
    """The last two parts of a path (``kitti_object/training``), for a progress label."""
    parts = Path(path).parts
    return "/".join(parts[-2:]) if parts else str(path)


def progress_bar(enabled: bool, title: str, *fields: str):
    """A rich ``Progress``: ``title``, the bar, done/total, one text column per entry of
    ``fields`` (rich templates such as ``"{task.fields[rate]:.1f} scans/s"``), elapsed and
    remaining time. Disabled (draws nothing, still accepts tasks and updates) when not
    ``enabled``, e.g. for ``--no-progress`` or in tests."""
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )
    from rich.table import Column

    def kept(column):
        # counts, rates and times never wrap or shrink: a long label gives way instead
        column.get_table_column().no_wrap = True
        return column

    label = TextColumn(title, table_column=Column(no_wrap=True, overflow="ellipsis"))
    bar = Progress(label, BarColumn(bar_width=BAR_WIDTH), kept(MofNCompleteColumn()),
                   *(kept(TextColumn(f)) for f in fields), kept(TimeElapsedColumn()),
                   kept(TimeRemainingColumn()), disable=not enabled, transient=False)
    # what the other columns need at most: bar, 9999/9999, each field, two times, spaces
    reserved = BAR_WIDTH + 9 + FIELD_WIDTH * len(fields) + 2 * 7 + 2 * (len(fields) + 4)
    label.get_table_column().max_width = max(12, bar.console.width - reserved)
    return bar
