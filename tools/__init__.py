"""Scripts over the lab and the pose library (run as ``python tools/NAME.py``); a package
only so that ``make lint``'s import contracts cover them."""
