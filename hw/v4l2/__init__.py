"""The kernel's path to a UVC camera: ``v4l2:///dev/videoN`` (our own small ioctl layer)."""
