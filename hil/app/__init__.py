"""The application layer: the sequences a person starts (a run on an arm, on the mock or on
hardware) as objects with progress, an event stream and a stop, which any face drives.

The command line (:mod:`hil.cli`) and the local web page (:mod:`hil.ui`) both translate
their input into calls here; neither holds a sequence of its own. The layer imports neither
torch nor a web framework: a robot computer runs it with the runtime dependencies alone
(the mock needs the ``sim`` extra).
"""
