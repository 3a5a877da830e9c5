# hadolint for docker/*.Dockerfile (tests/roof/test_docker.py).
ignored:
  - DL3008  # Debian package versions are not pinned: the slim base's release pins them, and its pins move
