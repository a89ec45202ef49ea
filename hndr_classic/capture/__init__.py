"""Capture tools: import of the iPhone app's raw recordings, hand-shake analysis,
and the micro-baseline parallax maths (disparity curves, plane rectification,
anaglyphs)."""
