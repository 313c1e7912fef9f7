"""Metric sinks: JSON lines, tensorboard scalars, multi-seed means, history curves."""

from __future__ import annotations

import struct

from asap_jax.metrics_log import MetricsLogger, ProgressBar, read_jsonl
from asap_jax.training import History


def _read_scalars(logdir):
    """{tag: [(step, value)]} from the TFRecord event files tensorboardX wrote."""
    from tensorboardX.proto import event_pb2

    scalars = {}
    for path in sorted(logdir.iterdir()):
        data = path.read_bytes()
        pos = 0
        while pos < len(data):
            (length,) = struct.unpack("<Q", data[pos : pos + 8])
            record = data[pos + 12 : pos + 12 + length]  # skip length and its CRC
            pos += 12 + length + 4  # and the data CRC
            event = event_pb2.Event.FromString(record)
            for value in event.summary.value:
                scalars.setdefault(value.tag, []).append((event.step, value.simple_value))
    return scalars


def test_logger_writes_jsonl_and_tensorboard_with_prefixes(tmp_path):
    logger = MetricsLogger(tmp_path, history=[{"chunk": 1, "env_steps": 10, "train/a": 1.0}])
    logger.log(
        {
            "chunk": 2,
            "env_steps": 20,
            "train/a": 2.0,
            "eval/return": [1.0, 3.0],
            "train/none": None,
            "note": "x",
        }
    )
    logger.close()
    records = read_jsonl(tmp_path / "metrics.jsonl")
    assert [r["chunk"] for r in records] == [1, 2]
    assert records[1]["eval/return"] == [1.0, 3.0]
    scalars = _read_scalars(tmp_path / "tb")
    assert scalars["train/a"] == [(20, 2.0)]
    assert scalars["eval/return"] == [(20, 2.0)]  # mean over seeds
    assert "train/none" not in scalars and "note" not in scalars


def test_logger_rewrites_jsonl_from_the_given_history(tmp_path):
    (tmp_path / "metrics.jsonl").write_text(
        '{"chunk": 1, "env_steps": 1}\n{"chunk": 2, "env_steps": 2}\n'
    )
    MetricsLogger(tmp_path, tensorboard=False, history=[{"chunk": 1, "env_steps": 1}]).close()
    assert read_jsonl(tmp_path / "metrics.jsonl") == [{"chunk": 1, "env_steps": 1}]


def test_history_splits_train_and_eval_and_gives_curves():
    h = History(
        records=[
            {"chunk": 1, "env_steps": 100, "train/r": 1.0, "time/chunk_s": 0.1},
            {"chunk": 2, "env_steps": 200, "train/r": None, "eval/return": 5.0},
        ]
    )
    steps, values = h.curve("train/r")
    assert steps.tolist() == [100] and values.tolist() == [1.0]
    assert [r["chunk"] for r in h.eval] == [2]
    assert "eval/return" not in h.train[1]


def test_disabled_progress_bar_is_silent(capsys):
    bar = ProgressBar(3, enabled=False)
    bar.update({"env_steps": 5, "train/episode_return": 1.0})
    bar.close()
    assert capsys.readouterr().out == ""
