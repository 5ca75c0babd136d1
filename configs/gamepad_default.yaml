# Default gamepad mapping for `python -m rsajax.play` and `python -m rsajax.study`.
# An Xbox-style pad as SDL numbers it: axis 0/1 = left stick x/y, 3/4 = right stick x/y
# (stick pushed up reads -1). Each action component reads one axis:
#   value = dead_zone(-axis if invert else axis), dead_zone rescaled so full deflection = +-1.
# Write your own with `python -m rsajax.play --env lunar_lander --calibrate --gamepad-config FILE`.
lunar:
  dead_zone: 0.1
  start_button: 0   # A: start the next episode / answer yes
  pause_button: 7   # Start: pause
  axes:
    main_engine: {axis: 4, invert: true}   # right stick up = full thrust (+1)
    lateral: {axis: 3, invert: false}      # right stick right = push right (+1)
drone:
  dead_zone: 0.1
  start_button: 0
  pause_button: 7
  axes:
    thrust: {axis: 1, invert: false}   # left stick up (-1) = climb
    roll: {axis: 3, invert: false}     # right stick right = roll right
    pitch: {axis: 4, invert: false}    # right stick up (-1) = nose down, fly forward
    yaw: {axis: 0, invert: false}      # left stick right = turn right
