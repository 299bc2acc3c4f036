# The simulated profile: `lamp demo` runs with it, `lamp run MISSION -o OUT --profile simulated` too.
# It holds nothing: lamp run's defaults are what the simulated missions need. Until 2026-12 it
# multiplied the odometry's translation sigmas by 4 (the simulated sources' slow errors are 1.2-2.9x
# the sigmas they claim); the robots now estimate that factor from their own consecutive scans and
# apply it (robot.odometry_self_calibration), which does as well without ground truth (docs/results.md).
# Kept so that scripts naming the profile go on working; a --settings file and --set go over it.
{}
