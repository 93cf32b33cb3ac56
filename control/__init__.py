"""What the agents and the world share about the control problem, below both daemons.

* :mod:`.problem`: a scenario file -> a validated, prepared :class:`Problem`;
* :mod:`.options`: run options parsed one way for everyone (spawn, retire, density
  schedule, density specs);
* :mod:`.law`: the control laws (this paper's and the baselines), pure functions;
* :mod:`.exact`, :mod:`.lu`: the Table I comparisons (exact-gradient descent after
  Marier et al.; visibility partition and path planning after Lu et al.), which need
  their neighbours' cells or views as well.

Imports protocol and geometry only.
"""
