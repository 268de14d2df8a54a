# Benchmark suites: an env (id + config merged over its default_config) and scenarios.
# Seeds: every suite has disjoint train / validation / test seed ranges ([start, count]);
# training uses train and validation only, the benchmark the test seeds. The defaults below
# (train 0.., validation 1,000,000.., test 2,000,000..) apply unless a suite overrides them.
# Add your own suites in a YAML file of the same shape: lexbus bench --suite-file FILE.
defaults:
  env: BusDecel-v0
  seeds:
    train: [0, 1000000]
    validation: [1000000, 100000]
    test: [2000000, 100000]

suites:
  paper:
    description: "the paper's scenarios (Figs. 2-6, 9), cycled; the seed draws the passengers"
    scenarios: [paper-fig2, paper-fig3, paper-fig4, paper-fig5, paper-fig6, paper-fig9]
    config: {}

  sudden-obstacle:
    description: "objects and people appearing suddenly 10-90 m ahead (Secs. III-IV)"
    config:
      route_length: 300.0
      time_limit: 60.0
      obstacles: {rate: 0.1, distance: [10.0, 90.0], clear_time: [5.0, 15.0]}
      lead_vehicles: {probability: 0.0}
      lights: {per_km: 0.0}
      pedestrians: {per_km: 0.0}
      bus_stops: {per_km: 0.0}

  lead-vehicle:
    description: "a lead vehicle that brakes hard at random"
    config:
      route_length: 300.0
      time_limit: 60.0
      obstacles: {rate: 0.0}
      lead_vehicles: {probability: 1.0, gap: [15.0, 60.0], speed: [5.0, 11.11],
                      brake_rate: 0.1, brake_decel: [1.0, 6.0], brake_duration: [1.0, 4.0]}
      lights: {per_km: 0.0}
      pedestrians: {per_km: 0.0}
      bus_stops: {per_km: 0.0}

  red-light:
    description: "traffic lights and bus stops: stop exactly at the line, gently"
    config:
      route_length: 300.0
      time_limit: 80.0
      obstacles: {rate: 0.0}
      lead_vehicles: {probability: 0.0}
      lights: {per_km: 6.0, min_distance: 40.0}
      pedestrians: {per_km: 0.0}
      bus_stops: {per_km: 2.0, dwell: [3.0, 6.0]}

  pedestrians:
    description: "pedestrians on the sidewalk, half of whom step in (Sec. VII)"
    config:
      route_length: 250.0
      time_limit: 60.0
      obstacles: {rate: 0.0}
      lead_vehicles: {probability: 0.0}
      lights: {per_km: 0.0}
      bus_stops: {per_km: 0.0}
      pedestrians: {per_km: 12.0, step_in_probability: 0.5, time_to_step_in: [0.5, 3.0],
                    trigger_distance: [10.0, 60.0], clear_time: [2.0, 6.0]}

  mixed:
    description: "everything at once at the env's default rates, on a 400 m route"
    config:
      route_length: 400.0
      time_limit: 90.0
      obstacles: {rate: 0.05}

  traffic:
    description: "BusTraffic-v0: highway-env traffic, cut-ins, hard braking, curves"
    env: BusTraffic-v0
    config: {time_limit: 40.0}
