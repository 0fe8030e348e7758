"""The SITL process programs: sims, onboard controllers, radio, recorder."""
