"""Board HALs: one module per supported microcontroller board (pico_w.py is the reference build)."""
