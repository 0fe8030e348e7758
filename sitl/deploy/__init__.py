"""Deployment: the process table, the local launcher, docker compose."""
