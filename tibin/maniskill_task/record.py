"""ManiSkill's ``RecordEpisode`` for ``BinPackSuction-v1``, with videos of the motion.

In high-level mode one ``env.step`` is a whole pick and place (about 80 control steps), so
ManiSkill's wrapper, which renders one frame per ``step``, makes a video of one frame per box.
:class:`RecordEpisode` is that wrapper unchanged (trajectories, states, options), except that
during each high-level step the env captures a frame every ``env.unwrapped.frame_every``
control steps (default 2: 10 frames per simulated second at the task's 20 Hz control) and they
go into the video before the step's own frame. Low-level mode records as ManiSkill does (one
frame per control step already). Replay: :mod:`tibin.maniskill_task.replay`.
"""

from __future__ import annotations

from mani_skill.utils.wrappers.record import RecordEpisode as _ManiSkillRecordEpisode


class RecordEpisode(_ManiSkillRecordEpisode):
    __doc__ = __doc__

    def step(self, action):
        u = self.env.unwrapped
        motion = bool(self.save_video and getattr(u, "high_level", False))
        if not motion:
            return super().step(action)
        before, u.capture_frames = u.capture_frames, True
        n0 = len(u.frames)
        try:
            out = super().step(action)
        finally:
            u.capture_frames = before
        frames = u.frames[n0:]
        del u.frames[n0:]  # kept once, in the video
        if frames and self.render_images:  # before the step's own frame (the last one)
            self.render_images[-1:-1] = frames
        return out
