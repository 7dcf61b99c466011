"""The top floor: the command lines that combine packages (ARCHITECTURE.md, "entry points").

``drive`` runs on the truck from ``inference`` alone; ``drive --sim`` adds the simulator (``sitl``) and
``drive --check`` the preflight (``deploy``). Nothing imports this package; no package below it imports
another upwards to make a command work.
"""
