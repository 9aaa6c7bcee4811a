"""``python -m vision_mscp`` (needed by torchrun)."""

from vision_mscp.cli import main

if __name__ == "__main__":
    raise SystemExit(main())
