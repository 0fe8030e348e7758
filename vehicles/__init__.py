"""Pure math: models, control laws, gain design, wind and noise. No I/O, no clocks."""
