"""The actuated mode (the paper's Fig. 16): motors drive the cables, the tip follows CRTK
commands, and the springs in series still sense the force. ``drives``: the motor drives' seam;
``planner``: goals to motor angles; ``controller``: the state machine, the loops and the safety."""
