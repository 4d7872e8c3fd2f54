# The full swarm (router, db, aggregator, env, N uav, detector, face, emotion) arrives with the
# services issue. Until then this file runs the one thing that exists: a baseline evaluation.
# No Docker engine runs on the project's build machines; this file is validated, not run, there.
services:
  evaluate:
    image: python:3.11-slim
    working_dir: /app
    volumes:
      - .:/app
    command: ["bash", "-c", "make run"]
