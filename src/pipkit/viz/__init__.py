"""Pictures: BEV and camera renderers (OpenCV, PNG/MP4)."""
