"""The acquisition source a service configuration names (``[acquisition]``), stream by stream."""

from __future__ import annotations

from typing import Any

__all__ = ["open_sources"]


def open_sources(cfg: Any, index_origin: int = 0) -> dict[str, Any]:
    """The configured source's streams by kind (not opened yet); ``index_origin`` is the acquisition
    index of the first sample (the synthetic subject's drift checks come in acquisition indices).

    ``cfg`` is the ``[acquisition]`` section.  Replaying a recorded MCAP session needs its format
    registered first (``import storage.replay``, as the acquisition service does).

    Raises
    ------
    ValueError
        For an unknown source, or a replay with no signal file.
    """
    from shared.acquisition.replay import open_replay
    from shared.acquisition.synthetic import SyntheticSource
    from shared.synthetic import SubjectConfig, SyntheticSubject

    speed = float(cfg["speed"]) or None  # 0 = as fast as possible
    duration = float(cfg["seconds"]) or None
    kind = cfg["source"]
    if kind == "synthetic":
        subject = SyntheticSubject(SubjectConfig(seed=int(cfg["seed"]), experiment=str(cfg["experiment"]),
                                                 month=float(cfg["month"]), subject=str(cfg["subject"]),
                                                 eeg_rate=float(cfg["eeg_rate"])))
        exp = subject.config.exp
        streams = ["eeg"] + (["tracker"] if exp.has_ground_truth else []) + (["emg"] if exp.arm_moves else [])
        # 20 ms blocks, as an amplifier's driver delivers them: the generator costs ~0.25 ms a call
        return {s: SyntheticSource(stream=s, subject=subject, block_s=0.02, speed=speed, duration_s=duration,
                                   index_origin=index_origin) for s in streams}
    if kind == "replay":
        out = {}
        for stream, key in (("eeg", "eeg_file"), ("emg", "emg_file"), ("tracker", "positions_file")):
            if cfg[key]:
                mcap = str(cfg[key]).lower().endswith(".mcap")
                if stream == "tracker" and not mcap:
                    options = {"speed": speed}
                else:
                    options = {"kind": stream, "speed": speed, "block_s": 0.02}
                out[stream] = open_replay(cfg[key], **options)
        if "eeg" not in out and "emg" not in out:
            raise ValueError("acquisition.source = 'replay' needs acquisition.eeg_file or acquisition.emg_file")
        return out
    raise ValueError(f"acquisition.source must be 'synthetic' or 'replay'; got {kind!r}")
