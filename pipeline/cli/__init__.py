"""The ``lapose`` command line.  Each sub-command lives in its own module exposing
``register(subparsers)``; :mod:`.main` lists them.  Heavy imports (torch, bpy) happen
inside the command functions so ``lapose --help`` stays fast."""
