"""The examination as plain, typed steps, with no Qt: the wizard's workers and `echogui exam`
run the same functions.

    devices.connect        profile -> DeviceSet (the simulated world started, LiDAR, robot, gate)
    calibrate.calibrate    plan -> tour -> diversity -> capture -> solve
    sweeps.plan_sweeps     the two sweep paths and the gate's verdict on each
    sweeps.run_sweeps      the capture (saved as it happens) -> the raw cloud
    estimate.run_estimate  preprocessing -> registration -> p_S, n_S
    move.move_to_pose      the pre-contact pose, every segment gated
    move.clear_of_the_body the retreat along the probe axis from near the patient
    examination            the results so far and the session folder they are saved in
    exam.run_exam          all of it in order, headless (`echogui exam`)

Every step reports through `progress(stage, fraction)` and honours `stop` (a
`threading.Event`: STOP, Cancel); `control.Stopped` says it stopped on request.
"""
