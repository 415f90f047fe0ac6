"""``mekf``: a multiplicative (error-state) Kalman filter on the unit quaternion.

Why a second estimator: the paper's filter (``paper_filter``) keeps Euler angles in the state
and feeds gyro rates in as Euler-angle rates; that is exact only near level and singular at
pitch ±90°, and its covariance ignores every error the gyro makes besides white noise.

Frames: NED navigation, FRD body. Nominal state: ``q`` (ned_from_body) and gyro bias ``b``
(rad/s, FRD). Error state (6): ``δθ`` — a small rotation in NED, ``q_true = exp(δθ) ⊗ q`` —
and ``δb``. With ``C = C(q)``:

    prediction   q ← q ⊗ exp((ω - b) dt)                     (exact rotation, any angle)
                 F = [[I, -C dt], [0, I]]
                 Q = diag((σ_g² dt² + (k_sf |ω| dt)²) I, q_b² dt I)
                 P ← F P Fᵀ + Q
    accelerometer  a = LP_τ(C f) in NED (updated every sample, rotated with every correction),
                 z = a / |a|,  h = e = (0, 0, -1),  H = [[e]×, 0]
    magnetometer   heading of C m in NED: z = -atan2(m_n,E, m_n,N) is δθ_z: H = [0 0 1 | 0 0 0]
                 (yaw only: no gain on roll and pitch; an undetected field error still
                 reaches them a little through the bias, once the device turns)
    at rest      z = ω (the raw gyro): H = [0, I]   (tightens the bias)
    update       K = P Hᵀ (H P Hᵀ + R)⁻¹, x = K y, P = (I-KH) P (I-KH)ᵀ + K R Kᵀ (Joseph)
    reset        q ← exp(δθ) ⊗ q, b ← b + δb

Noise by evidence, not by fixed thresholds alone:
- Why a low-passed accelerometer in NED: linear acceleration is the derivative of a velocity
  that stays bounded for anything held or worn, so its low-pass over τ is at most about
  ``v/τ``, while a tilt error passes the low-pass unchanged (the idea of VQF, Laidig & Seel
  2023, here as a Kalman measurement). Its noise is coloured (correlation time ≈ τ); a
  coloured noise of variance σ² and correlation time τ is equivalent to a white noise of
  per-sample variance ``σ² · 2τ/dt``, which is the R it gets. σ² comes from the evidence:
  the linear-acceleration variance ``|f - Cᵀ(0,0,-g)|²`` (fast attack, slow release), capped
  at ``(acc_lp_velocity_m_s/τ)²``; at rest it is the sensor noise alone, so a still device
  converges at once and a tapped one is de-weighted at once.
- The magnetometer's heading error after calibration is also slowly varying (residual
  calibration, local fields); it enters the same way (``mag_heading_sys_rad``, ``mag_tau_s``).
- The magnetometer's delay: a magnetometer reads the field late behind its time stamp (its
  own low-pass and read-out), so while the body turns at ``ω`` its field is rotated by ``ωΔ``
  against the attitude at the stamp. The field is moved back, ``m ← m - Δ ω × m``, with ``Δ``
  learned from the heading innovations: high-passed, their regression on what ``Δ`` changes
  of the heading gives ``Δ`` (``mekf_kernel._mag_delay``). The BROAD sensor's field matches
  the motion capture best 10-15 ms before its stamp (its accelerometer at the stamp); the
  filter learns 10-13 ms on every undisturbed trial, and the mean total RMSE falls from 2.40°
  to 2.02° (trial 21: 4.64° → 2.65°). The tyrex phone's learns 27-50 ms. With the field on
  time, the filter does better trusting it more in fast motion: ``gyr_scale_error`` went from
  2 % to 3 % (BROAD mean 2.02° → 1.90°; 1.5 %: 2.17°, 2.5 %: 1.94°, 4 %: 1.92°, 5 %: 1.99°).
- Timing within a step: the prediction turns ``q`` by the step's rate over (t_{k-1}, t_k], so
  the rate belongs to the middle of the step, and so does an accelerometer sample that averages
  over its step (an IMU's digital low-pass). The specific force is therefore read in the
  attitude half a step back, ``C(q ⊗ exp(-(ω - b) dt/2)) f``. The BROAD mean total RMSE falls
  from 1.90° to 1.83° (trial 21: 2.38° → 1.98°); taking the gyro sample for the rate at its
  stamp instead (trapezoid propagation, accelerometer at the stamp) gives 1.97°.
- Rate independence: every noise enters per second, not per sample (a white noise of
  per-sample variance ``σ² · T/dt`` for correlation time ``T``), so the tuning holds at any sample
  rate. The gyro's scale error in the design Q is a white rate noise of correlation time
  ``gyr_scale_white_s`` (3.5 ms, one BROAD step, where it was tuned); written per sample, as
  ``(k|ω| dt)²``, it made a 48 Hz device trust its gyro 5.7 times less in motion. With both
  changes the BROAD trials averaged down to 95 Hz and 48 Hz (field at 24 Hz) score 1.87° and
  1.97° against 2.25° and 2.94° before (``benchmarks/sample_rates.py``).
- Dropped rows: the filter tracks the device's sample period as a running median of its steps
  (2 % up or down per step: one odd step, a stamp microseconds after the last or a gap, moves it
  by 2 %, and a device that changes its rate for good is followed within 35 steps per halving
  or doubling). A step longer than 1.75 periods spans rows the stream lost; the row's rate
  covers its own period and the rate halfway between the previous row's and this one's covers
  the rest. On the BROAD trials at 95 Hz with 5 % / 20 % of the rows lost at random (``benchmarks/sample_rates.py --hz 100 --drop F``),
  the mean total RMSE is 1.96° / 2.33° (2.16° / 3.35° holding the row's rate over the whole
  step; 1.87° with every row).
- Magnetic disturbance: field strength and dip angle are compared with a reference (the
  calibrated strength, or learned from the first undisturbed samples); beyond the limits the
  magnetometer is not used (``mag_disturbed``), and the yaw covariance grows by the gyro model
  meanwhile. A new field that stays steady for ``mag_new_field_s`` becomes the reference. A
  field whose strength no Earth field has (``SensorParams.earth_field_min_uT`` / ``_max_uT``)
  is never used nor learned as the reference: a raw phone magnetometer's hard-iron offset can
  be hundreds of µT, and its field, turning with the phone, would read as a heading that
  hardly moves and teach the gyro bias that (a simulated phone with the tyrex Nexus 5's
  420 µT: tilt RMS 1.13° → 0.44°, z bias error 0.58 °/s at σ 0.04 °/s → 0.04 °/s). The dip
  is read through the filter's tilt, so its limit widens by ``mag_dip_sigmas`` (3) σ of what the
  tilt's published error makes of it (about the horizontal axis across the field): a device
  whose tilt is still uncertain does not take its own tilt error for a disturbed field. A
  simulated walker's undisturbed field was flagged on 19-20 % of its rows (56-62 % of its first
  5 s), now 5.7-9.0 %; tyrex from a cold start 8.98° → 8.14°, with the service's calibration
  4.37° → 4.16°, from Android's gyro bias 6.00° → 6.07°; the BROAD figures are unchanged to
  0.01° (the sensor's tilt is known there when its field is disturbed). Without a dip gate at
  all tyrex would score 7.74° from a cold start, but BROAD 32 (the magnet) 5.24° against 1.79°.
- The first heading: the field's heading read through the tilt as it stands then, which on
  the first sample is one accelerometer sample's (σ 2.9°, allowing 0.5 m/s² of motion). So
  its variance is the field's own error plus what the tilt's error makes of it through the
  dip, ``tan²(dip) σ_N²`` (7° at 68°), and it is correlated with the tilt (and through it with
  the bias) accordingly (``mekf_kernel._heading_taken``); the accelerometer, as it levels the
  tilt, then corrects that heading too. Until session 21 the first heading had one
  measurement's variance and no correlation: a static phone pushed by 0.4 m/s² for its first
  3 samples kept a heading 5° off at σ 0.77°, reading ``aligned``, and lost it only at the
  field's τ; now it is within 1° of the unpushed phone's at 2 s
  (``test_a_first_heading_read_through_a_pushed_tilt_is_corrected_as_the_tilt_is``). The first
  tilt's variance is the same about North and East whatever the attitude (one sample's vertical
  is off by a rotation about a horizontal axis); built in the Euler angles until session 21, a
  phone held upright got nearly none about one axis (0.5° instead of 2.9° at 80° of pitch)
  (``test_a_first_tilt_is_as_uncertain_about_every_horizontal_axis_whatever_the_attitude``). Phones
  in a hand from the first sample (60 simulated, 0.1-0.5 m/s² of hand motion): 83 % of the
  first heading's errors within 2σ before, 100 % now. Tyrex from a cold start 9.73° → 8.98°,
  with the service's calibration 4.84° → 4.37°, from Android's gyro bias 5.42° → 6.00°
  (its heading 0.6-1.1° different over the first 2 s, which the 10 s fit carries); the BROAD
  mean 1.83° → 1.84°.
- A heading the gyro carried wrong: a knock or a drop beyond the gyro's range, or a rate
  glitch, turns the estimate by an angle no covariance foresaw, and a field that then agrees
  with the reference in strength and dip would pull the heading back only at the field's τ,
  while the published σ calls it right (a static phone whose gyro read 30 rad/s on three axes
  for 20 ms: yaw 36.4° off at σ 1.42°, reading ``aligned``, still 16° off 16 s later). So the
  field's heading against the filter's, low-passed over 0.5 s, is compared with what the
  published covariance and ``budget_mag_heading_rad`` allow: beyond ``mag_fault_sigmas`` times
  that and beyond ``mag_fault_min_rad`` for ``mag_fault_s`` on end, the filter takes the
  field's heading again: the low-passed one (its noise averaged), whose error is the field's
  own and what the tilt's error makes of it through the dip, with the covariances that
  follow. The bias variance reopens to ``bias_repeatability_rad_s`` (the bias learned while
  the attitude was wrong is as suspect: on a waving phone the glitch moved it by 0.26 / 0.57
  °/s at σ 0.05 / 0.15 °/s); rest or the field teach it again. That phone: yaw 1.2° off at σ
  0.79° 5 s after the glitch, 0.8° after 15 s (without the check 29.2° and 17.8° at σ 1.24°
  and 0.88°, reading aligned). The 25° floor is above what the field itself does wrong, with
  a margin: at 7.5° the check fires once on the tyrex walk with Android's hard-iron offset, at
  10° on no recording (a first version, which did not start afresh after a disturbed field,
  fired there at 12.5° and took the cold start from 9.73° to 11.11°). At the defaults it fires
  on no recording, so the estimates there are bit for bit what they were without the check.
- The same for the vertical, in motion (at rest each sample levels the filter at once): the
  same glitch on a waving phone left its tilt 46.6° off at a published σ of 0.98°, 10.1° off
  7 s later and 2.7-4.5° off after 15-24 s at σ 0.39°. The low-passed specific force (NED) as
  strong as gravity alone, within ``level_fault_norm``, but turned from the filter's vertical
  by more than ``level_fault_sigmas`` times the published tilt σ and at least
  ``level_fault_min_rad``, for ``level_fault_s`` on end, has the attitude leveled to it about a
  horizontal axis, with the tilt variance of one sample as at the start, and the bias variance
  reopens as above. What tells this from a linear acceleration is the strength: a horizontal
  one that tilts the specific force by d makes it g / cos d (3.5 % at 15°, 10 % at 25°), a
  vertical the gyro carried wrong leaves it g. That phone: tilt 2.3° off 3 s after the glitch;
  from 10 s after it, tilt and yaw at most 0.83° and 2.44°, every error within 2σ (without the
  two checks 5.3° and 8.3°, none of the tilt errors within 2σ). It fires on no recording, at
  half its angle and twice its strength tolerance (7.5°, 10 %) on none either; at 3.75° it
  fires on BROAD 10 (the slow translation), at 5° nowhere.
- While either check's gate is exceeded and it has not yet acted, the published covariance
  carries the disagreement as a 1-σ of its own (about North and East for the level check,
  about down for the heading check), so the device reads ``aligning`` for that second instead
  of ``aligned`` with a heading 33.5° off at σ 1.38° (the static phone above); a disagreement
  that ends before ``*_fault_s`` takes it away again. A disturbed field, or rest (which levels
  at once), ends a check's wait. On every recording the gates are never exceeded.
- A heading held wrong, within the heading check's gate: the field's low-passed heading
  disagrees with the filter's by d, and d² beyond ``heading_excess_sigmas``² (4) times what the
  published covariance and the field's slowly varying error allow is added to the published yaw
  variance, until the disagreement is explained again (session 23). The estimate does not move;
  what the covariance explains at 2σ is left alone. A calibrated phone turning at 0.5 or 2 °/s
  about the vertical from a cold start reads at rest, takes the rate for its z bias, and its
  heading lags the field by 5-8° or up to 25°; it read ``aligned`` there with its yaw beyond 3σ
  on 2,077 / 2,535 of 2,700 rows (3 seeds), and with this alone on 0 / 39-46, the latter in the
  0.4 s after the heading check acts (``benchmarks/slow_turns.py``; the field's heading over a
  rest, "Rest" below, now removes most of that lag). On the recordings only the yaw σ moves
  (tyrex's yaw within 2σ 6.3 → 43.3 %; BROAD's figures move by at most 0.1 point,
  docs/CONSISTENCY.md "Session 23").
- Rest: the gyro deviates from its own low-pass by less than ``rest_gyr_rad_s`` and the
  accelerometer from its low-pass by less than ``rest_acc_m_s2`` for ``rest_min_s``, the gyro's
  low-pass is within ``rest_rate_rad_s`` + 3σ of the bias, and the specific force (low-passed
  over 0.05 s) turns by less than ``rest_turn_rad`` (0.5°) meanwhile. The last is since session
  21: from a cold start the bias's 3σ is 15 °/s, and a phone turning slowly and smoothly in a
  hand (a few °/s) passed the other tests, so the filter took the rate for its bias at once
  (the at-rest update trusts the gyro to its noise) and carried a tilt 12° off at σ 0.6° 3 s
  later. At rest the gyro's reading also carries, beyond its noise, the mean rate of whatever
  turn the specific force shows since the rest began (beyond 2σ of its own noise). What still
  passes: a slow turn about the vertical alone, which the specific force does not see (the
  field's heading over the rest tells it, below), and the pause at either end of a
  slow turn back and forth: a phone rocked by ±6° at 0.5 rad/s reads at rest for about a
  second near each end, and the specific force turns away from where it
  was when the rest began and back through it, so the turn test sees little. The at-rest
  updates took up to 0.5 °/s of its rate for the bias at σ 0.03 °/s, and its tilt drifted by
  2.1-3.1° at σ 0.2° before the next end, reading ``aligned`` more than 1° off (session 21).
  Since session 22, when a rest ends, the turn the specific force shows since the device came
  to be at rest (beyond 2σ of its noise, over the time since) is a mean rate that the bias
  took, and the bias took it in the share w of its information that the rest gave (1 from a
  cold start, about 0 after a long rest before); (w × that rate)² is a floor on the bias's
  variance about the turn's axis, in ``p`` and ``pb`` (``mekf_kernel._bias_floor_along``):
  that error is common to every sample of the rest, which white noise in each sample's R
  cannot carry. The same phone's tilt stays within 0.9°, and it reads ``aligned`` with no
  tilt beyond 1°. Within the rest nothing changes. Only about
  the horizontal axis of the turn: a bias reopened about the vertical lets the heading drift
  where the field is rejected (BROAD 32 4.71° instead of 1.69°).
- A rest turning about the vertical (session 23; ``mekf_kernel._rest_yaw``). A calibrated
  phone turning at 0.5 or 2 °/s about the vertical from a cold start (a turntable, a slow
  vehicle, a phone turned slowly on a table) passes every test above: the at-rest updates took
  the rate for the z bias and held the heading still while the field turned, which pulled it
  back only at its τ, so the yaw lagged by 8.4° or 26° (``benchmarks/slow_turns.py``). Within
  the second a rest takes to count, the field cannot tell such a turn (σ 0.5 µT on a 19 µT
  horizontal field is 1.5° of heading per sample, a rate to about 0.7 °/s over a second), but
  over the rest it can: the field's heading (the heading innovation plus the filter's own turn
  about the vertical since the fit began) is fitted with a line against time, once the tilt's
  error makes less of the heading than one sample's noise. Its rate beyond ``rest_yaw_sigmas``
  (5) σ and ``rest_yaw_rate_rad_s`` (0.1 °/s), after at least 1 s, refutes the rest about the
  vertical: the bias along the body's vertical takes out what the filter's own rate lacks of
  the line's, with the line's variance along it at least, the heading is taken from the line,
  and the device is not at rest until the filter's rate about the vertical is within 3σ of
  none (or it moves otherwise). While it turns, each fit as long as the last and more
  (doubling) is a measurement of that bias. σ counts at most 50 independent field samples a
  second: the BROAD sensor's field, 200 samples a second, low-passed and held, read a 0.4 s
  rest at its start as a turn of 10 °/s at 5.2σ with every sample counted. The field's slowly
  varying error is a function of the attitude and the place, both fixed at rest, so only its
  white noise enters. A turn at a steady rate is one line through the fit; a field that steps
  at rest (a magnet, a current switched on near the device, within the disturbance detector's
  limits) is not, though a line across the step reads a turn beyond 5σ (a still phone whose
  field turned by 2° at 15 s took 0.11-0.16 °/s of bias from it on 3 of 5 seeds, at 5° on
  every one): the fit's early part (to its last split, each split twice as late as the one
  before) and its late part fitted apart must not explain it better than the one line by more
  than noise would (a Chow test, χ² with 2 degrees of freedom beyond 11.8), or the fit starts
  afresh. The fit also starts afresh after a disturbed field, a new calibration or a heading
  taken again. The phones above: yaw within 2.1° / 2.3° from 3 s on (RMS 0.39-0.58° /
  0.10-0.81°, against 5.4° / 15.3°), no row ``aligned`` wrongly. On every recording it never
  fires (``benchmarks/faults.py``; the largest rate there reaches 4.1σ at 0.08 °/s, and at half
  the σ and rate it fires once, on BROAD 06), and 20 still phones of 60 s never fire it
  (``tests/test_mekf.py``), so every figure of the accuracy table is the same.
- After a rest too short for the field (session 25). A phone rocked by ±6° about the vertical
  reads at rest for about a second at a time, too short for the fit above to judge, and its
  first rest took up to 2.75 °/s of the turn for the z bias at σ 0.03 °/s: the yaw then ran
  22-27° off until the heading check acted. When a rest ends that gave the bias most of what
  it knows (the share w of its information, as above, at least a half) and whose fit could not
  bound a turn to ``rest_yaw_rate_rad_s`` at ``rest_yaw_sigmas`` σ, the bias's variance along
  the body's vertical is at least w² times the variance of the rate the fit left open (the cold
  prior at most), in the gains and in what is published, so the field teaches that bias again
  and a later, longer rest's fit can refute the turn. A rest over which no field was fitted
  (none, or a disturbed one) is taken at its word, as before: nothing could doubt it. For
  ``YAW_DOUBT_S`` (30 s) after a fit has refuted a rest, a rest's bias along the vertical is
  published no better than its own fit bounds it so far, up to the rate that refutation showed
  (the gains unchanged), so a rocked device does not read ``aligned`` on the next short rest's
  word alone. The rocked phone
  (``benchmarks/slow_turns.py``, 3 seeds, 30 s, from 3 s on): yaw within 7.8-11.7° (RMS
  2.7-5.0°, against 9.1-15.8°), 96.5-97.0 % of it within 2σ, 20-21 of 2,700 rows ``aligned``
  with the yaw beyond 3σ and 1° (0-14 before, with the yaw 27° off and published so). A long
  rest bounds a turn to the floor (BROAD's first rests, a still phone) and a short one after a
  long one gave the bias little (w), so neither is touched: on the recordings it acted once,
  on BROAD 32's first rest cut short at 0.6 s, and every figure of the accuracy table,
  ``faults.py``, ``sample_rates.py`` and the time to ``aligned`` are the same.

The published covariance is the error budget ``Pb``, not the design covariance ``P``:
- ``P`` is what the gains are computed from; its Q treats the gyro's scale error as white
  noise per sample, which keeps the filter on the gyro through fast motion (tuned for
  accuracy, and the estimate is what the BROAD figures score).
- A scale error is not white: over a rotation it adds up coherently. ``Pb`` propagates the
  same estimator (the same F, H and the same gain K at every update, Joseph form, exact for
  any gain) under the noise the sensors really have: a scale error ``budget_gyr_scale_error``
  coherent over ``budget_scale_horizon_s`` (variance ``(k|ω|)² dt T`` per step), a random walk
  in the rotated angle (``budget_rotation_walk``² per rad turned: axis misalignment and
  g-sensitivity grow with rotation, not time) and the magnetometer's slowly varying heading
  error ``budget_mag_heading_rad``. ``Pb`` is the covariance of the estimate as computed,
  under that sensor model; it is what ``cov``, ``gyro_bias_sigma`` and the alignment state use.
  On the BROAD trials 92.9-99.8 % of the errors lie within its 2σ and the NEES is 0.8-4.6
  (ideal 3); the design ``P`` had 52-98 %. ``budget_gyr_scale_error`` went from 0.6 % to
  0.55 % when the accelerometer's half-step timing error, which the budget had covered, was
  removed (trial 21 would otherwise sit at 98.4 %, just above the 90-98 % band).
- A walker's turns (session 24). The gains bound what the low-passed specific force carries of
  linear acceleration by a hand-held device's velocity (``acc_lp_velocity_m_s`` over
  ``acc_lp_tau_s``: 0.1 m/s²). A device carried by a walker at v who turns at ψ̇ is accelerated
  by v ψ̇ toward the turn's centre for as long as the turn lasts (1.8 m/s², 10° of apparent
  tilt, at 1.4 m/s and 72 °/s), which the low-pass does not remove and the gains take for tilt.
  A device reads as carried by a walker (``mekf_kernel._gait``) once two windows in a row (3 s)
  have shown its specific force's strength, read at 50 Hz over 2.5 s, periodic at a step's or
  a stride's lag (0.3-0.8 s, autocorrelation beyond 0.5), by more than 0.5 m/s² RMS, while it
  turns about the horizontal by less than 60 °/s RMS (a hand that shakes a device periodically
  turns it fast: BROAD 21 shakes at 5 m/s² and turns at 320 °/s); it holds for 2.5 s after the
  last such window. Then
  ``Pb``'s accelerometer noise carries (``walk_speed_m_s`` × ψ̇)², ψ̇ the rate about the
  vertical low-passed over ``acc_lp_tau_s``, within what the accelerometer shows of linear
  acceleration. The gains stay as they are: with the term in them too the simulated walker's
  tilt halves (1.79° → 0.83-0.89°), but the tyrex walk gets worse (from its cold start 8.14° →
  10.27° at 0.7 m/s, 11.83° at 1.4 m/s; its tilt spread after the fit better, its heading's
  offset worse) (docs/CONSISTENCY.md, "Session 24"). The published tilt σ on that walk was
  0.5° at an error of 2° (pitch 12.5 % within 2σ), and it is now 2.1° (89.0 %); the dip gate,
  which reads the field's dip through that σ, rejects the field less where the tilt is honestly
  uncertain, which took its cold start from 8.14° to 7.74° (before the walker's field, next).
  No BROAD trial reads as walking (``python benchmarks/gait.py``).
- A walker's field (session 24). The field's slowly varying heading error (``mag_heading_sys_rad``,
  its white equivalent per sample ``sys² · 2τ / dt``) has the correlation time ``mag_tau_s``
  (10 s) of a device moved about one place, where that error is a function of its attitude
  and of where it is, both of which change slowly. A device carried by a walker moves through
  the building at v, and an indoor field's anomalies (steel, wiring, furniture) change over a
  metre or two, so the error decorrelates over ``walk_field_m`` / v (2 m / 1.4 m/s: 1.4 s):
  while the device reads as walking, τ is the shorter of the two, in the gains and the budget.
  The tyrex walk from a cold start with Android's starting offset: 7.74° → 6.20° (below
  Android's own fusion, 6.77°), from Android's bias 6.08° → 5.01°, with the service's
  calibration 4.16° → 3.78°; at 1 m and 4 m 6.08° and 6.51° from the cold start. The
  simulated walker's heading RMS 3.70° → 3.0° (its field has no anomaly). A walk is read only
  after two windows in a row (3 s) have read as one: a single 2.5 s window of a hand's slow
  back-and-forth translation read so on BROAD 10, and the field trusted more there for 3 s
  took its total from 0.80° to 0.89°; with two in a row no BROAD trial reads as walking at
  all, and every BROAD figure is what it was before the gait.
- The accelerometer's bias, which neither ``P`` nor ``Pb`` models (at rest a tilt and a bias
  look the same), is added to the published covariance when the device declares it
  (``SensorParams.acc_bias_m_s2``; ``mekf_kernel._acc_bias_floor``): its tilt about North and
  East, and the heading that tilt pulls through the field's dip. Without it the tilt σ at rest
  is the noise averaged away (0.013-0.016° on BROAD, where the true tilt error is 0.06-0.27°).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from service.core import mekf_kernel as kernel
from service.core.batch_kernel import N_ROW, BatchEstimator, WireResult
from service.core.params import GRAVITY_M_S2, SensorParams

FloatArray = NDArray[np.float64]
_NAN_ROWS: dict[int, FloatArray] = {}
# the lengths the scalar block had in earlier versions (``Mekf.upgrade_snapshot``)
OLDER_SCALAR_LENGTHS = (30, 40, 46, 54, 71, 78, 212)
_PARAM_ARRAYS: dict[tuple[float, ...], FloatArray] = {}


@dataclass
class MekfParams(SensorParams):
    """Settings of the ``mekf`` estimator (the sensor noise and limits: ``SensorParams``).

    Attributes:
        gyr_scale_error: scale-factor and axis-misalignment error of the gyro, as a fraction of
            the rate (MEMS gyros: 0.5-3 %); it dominates the attitude error in fast motion.
        bias_prior_rad_s: gyro-bias 1-σ before any evidence.
        bias_random_walk_rad_s2: bias instability, rad/s per √s.
        acc_lp_tau_s: low-pass time constant of the NED specific force, s.
        acc_lp_velocity_m_s: velocity scale that bounds what linear acceleration leaves after
            the low-pass, m/s.
        acc_release_s: release time of the linear-acceleration evidence, s.
        mag_heading_sys_rad, mag_tau_s: slowly varying heading error of the (calibrated)
            magnetometer and its correlation time.
        mag_new_field_s: a steady new field becomes the reference after this long, s.
        rest_gyr_rad_s, rest_acc_m_s2, rest_rate_rad_s, rest_min_s, rest_tau_s: rest detection.
        budget_gyr_scale_error, budget_scale_horizon_s, budget_rotation_walk,
        budget_mag_heading_rad: the error budget (the published covariance; module docstring):
        the gyro's scale error (fraction) and the horizon over which it adds coherently (s),
        the angle random walk per radian turned (rad/√rad), the magnetometer's slowly varying
        heading error (rad).
        mag_delay_s, mag_delay_sigma_s: the magnetometer's delay behind the gyro before any
            evidence, and its prior 1-σ; learned from the heading innovations (0 σ: held at
            ``mag_delay_s``), s.
        bias_known_rad_s: a bias estimate whose 1-σ is below this on every axis is worth
            remembering for the device's next start (``known_bias``), rad/s.
        bias_repeatability_rad_s: how far a MEMS gyro's bias moves between one run and the next
            (turn-on repeatability, temperature; consumer parts 0.1-1 °/s): the 1-σ added to a
            remembered bias when a start begins from it (``start_from_bias``), rad/s.
        gyr_scale_white_s: correlation time of the scale error as the design Q models it (a
            white rate noise of variance ``(gyr_scale_error |ω|)² · gyr_scale_white_s / dt``,
            the same per second at any sample rate), s.
        mag_fault_sigmas, mag_fault_min_rad, mag_fault_s: the heading check (module
            docstring): an undisturbed field whose heading, low-passed, disagrees with the
            filter's by more than this many σ and by at least this angle (rad) for this long
            (s) has its heading taken again; ``mag_fault_s`` 0 turns the check off.
        level_fault_sigmas, level_fault_min_rad, level_fault_s, level_fault_norm: the level
            check (module docstring): a low-passed specific force within this fraction of
            gravity's strength whose direction disagrees with the filter's vertical by more
            than this many σ and at least this angle (rad) for this long (s) has the attitude
            leveled to it; ``level_fault_s`` 0 turns the check off.
        mag_dip_sigmas: the dip gate of the disturbance detector widens by this many 1-σ of
            what the tilt's published error makes of the dip (the dip is read through the
            filter's tilt): ``mag_dip_limit_rad`` + this × σ_dip.
        rest_turn_rad: the most the specific force (low-passed over 0.05 s, body) may turn from
            where it pointed when the device began to read steady for it to be at rest, rad.
        heading_excess_sigmas: within the heading check's gate, the low-passed heading
            disagreement's square beyond this many σ (squared) of what the published covariance
            and the field's slowly varying error allow is added to the published yaw variance
            (module docstring, "A heading held wrong"); 0 turns it off.
        rest_yaw_sigmas, rest_yaw_rate_rad_s: at rest, a line fitted to the field's heading
            whose rate is beyond this many σ and this rate (rad/s) refutes the rest about the
            vertical (module docstring, "Rest"; ``mekf_kernel._rest_yaw``); 0 σ turns it off.
        walk_speed_m_s: the speed of a walker who carries the device, m/s: while the device
            reads as carried by one (``mekf_kernel._gait``), the published covariance's
            accelerometer noise carries the acceleration of the walker's turns, this × the rate
            about the vertical (module docstring, "A walker's turns"); 0 turns it off.
        walk_field_m: the distance over which the field's slowly varying error changes as the
            device is carried through a building, m: while the device reads as carried by a
            walker, that error's correlation time is the shorter of ``mag_tau_s`` and this /
            ``walk_speed_m_s`` (module docstring, "A walker's field").
    """

    gyr_scale_error: float = 0.03
    bias_prior_rad_s: float = math.radians(5.0)
    bias_random_walk_rad_s2: float = 2e-5
    acc_lp_tau_s: float = 1.0
    acc_lp_velocity_m_s: float = 0.1
    acc_release_s: float = 1.0
    mag_heading_sys_rad: float = math.radians(1.0)
    mag_tau_s: float = 10.0
    mag_new_field_s: float = 20.0
    rest_gyr_rad_s: float = math.radians(2.0)
    rest_acc_m_s2: float = 0.5
    rest_rate_rad_s: float = math.radians(0.3)
    rest_min_s: float = 0.5
    rest_tau_s: float = 0.25
    budget_gyr_scale_error: float = 0.0055
    budget_scale_horizon_s: float = 0.25
    budget_rotation_walk: float = 0.003
    budget_mag_heading_rad: float = math.radians(0.8)
    mag_delay_s: float = 0.0
    mag_delay_sigma_s: float = 0.03
    bias_known_rad_s: float = math.radians(0.25)
    bias_repeatability_rad_s: float = math.radians(0.5)
    gyr_scale_white_s: float = 0.0035
    mag_fault_sigmas: float = 6.0
    mag_fault_min_rad: float = math.radians(25.0)
    mag_fault_s: float = 1.0
    level_fault_sigmas: float = 6.0
    level_fault_min_rad: float = math.radians(15.0)
    level_fault_s: float = 1.0
    level_fault_norm: float = 0.05
    mag_dip_sigmas: float = 3.0
    rest_turn_rad: float = math.radians(0.5)
    heading_excess_sigmas: float = 2.0
    rest_yaw_sigmas: float = 5.0
    rest_yaw_rate_rad_s: float = math.radians(0.1)
    walk_speed_m_s: float = 1.4
    walk_field_m: float = 2.0


@dataclass(slots=True)
class MekfState:
    """Snapshot of the filter: nominal state, covariance and the detectors' memories.

    Arrays as ``mekf_kernel`` documents them; ``sc`` holds the scalars by index.
    """

    q: FloatArray = field(default_factory=lambda: np.array([1.0, 0.0, 0.0, 0.0]))
    bias: FloatArray = field(default_factory=lambda: np.zeros(3))
    p: FloatArray = field(default_factory=lambda: np.zeros((6, 6)))
    pb: FloatArray = field(default_factory=lambda: np.zeros((6, 6)))
    acc_lp_n: FloatArray = field(default_factory=lambda: np.array([0.0, 0.0, -GRAVITY_M_S2]))
    gyr_lp: FloatArray = field(default_factory=lambda: np.zeros(3))
    acc_lp: FloatArray = field(default_factory=lambda: np.zeros(3))
    sc: FloatArray = field(default_factory=kernel.new_scalars)

    @property
    def at_rest(self) -> bool:
        return bool(self.sc[kernel.AT_REST] > 0)

    @property
    def mag_disturbed(self) -> bool:
        return bool(self.sc[kernel.MAG_DISTURBED] > 0)

    @property
    def initialised(self) -> bool:
        return bool(self.sc[kernel.INITIALISED] > 0)


class Mekf(BatchEstimator):
    """Error-state Kalman filter on the quaternion; see the module docstring.

    The per-sample recursion is compiled (``mekf_kernel.run_batch``, numba); this class owns
    the settings and the state and shapes the output.
    """

    name = "mekf"
    __slots__ = ("_par", "mag_ref_norm_uT", "params", "state")

    def __init__(self, params: MekfParams | None = None, mag_ref_norm_uT: float | None = None) -> None:
        self.params = params or MekfParams()
        self.state = MekfState()
        self.mag_ref_norm_uT = mag_ref_norm_uT
        self._par = self._param_array()  # the settings are read once, here

    def reset(self, keep_drift: bool = False) -> None:
        """Forget the attitude; with ``keep_drift`` keep the bias estimate and its variance."""
        s = self.state
        fresh = MekfState()
        if keep_drift and s.initialised:
            fresh.bias = s.bias.copy()
            fresh.p[3:, 3:] = s.p[3:, 3:]
            fresh.pb[3:, 3:] = s.pb[3:, 3:]
            fresh.sc[kernel.KEEP_BIAS] = 1.0
        for i in kernel.KEPT_ON_RESET:
            fresh.sc[i] = s.sc[i]
        self.state = fresh

    @property
    def last_mag_uT(self) -> FloatArray:
        return self.state.sc[kernel.LAST_MAG : kernel.LAST_MAG + 3]

    @property
    def heading_resets(self) -> tuple[int, float]:
        """How often since the last (re)start the heading check has taken the field's heading
        again (module docstring), and the disagreement that made it do so the last time, rad."""
        sc = self.state.sc
        return int(sc[kernel.HEAD_FAULTS]), float(sc[kernel.HEAD_JUMP])

    @property
    def yaw_turns(self) -> tuple[int, float]:
        """How often since the last (re)start the field has shown a rest turning about the
        vertical (``mekf_kernel._rest_yaw``), and the rate it showed the last time, rad/s."""
        sc = self.state.sc
        return int(sc[kernel.YAW_TURNS]), float(sc[kernel.YAW_TURN_RATE])

    @property
    def walking(self) -> tuple[bool, float]:
        """Whether the device reads as carried by a walker at its last sample
        (``mekf_kernel._gait``), and for how long it has since the last (re)start, s."""
        sc = self.state.sc
        return bool(kernel.is_walking(sc, float(sc[kernel.LAST_T]))), float(sc[kernel.GAIT_WALK_S])

    @property
    def level_resets(self) -> tuple[int, float]:
        """How often since the last (re)start the level check has leveled the attitude to the
        specific force (module docstring), and by how much the last time, rad."""
        sc = self.state.sc
        return int(sc[kernel.LEVEL_FAULTS]), float(sc[kernel.LEVEL_JUMP])

    @property
    def mag_delay_s(self) -> float:
        """The magnetometer's delay behind the gyro the filter works with (learned, or
        ``mag_delay_s`` until it has evidence), s."""
        d = float(self.state.sc[kernel.MAG_DELAY])
        return self.params.mag_delay_s if math.isnan(d) else d

    def forget_mag_delay(self) -> None:
        """Learn the magnetometer's delay afresh (the field the device reports changed: a new
        calibration makes what was learned through the old one meaningless)."""
        sc = self.state.sc
        sc[kernel.MAG_DELAY] = sc[kernel.MAG_HP_Y] = math.nan
        sc[kernel.MAG_SGG] = sc[kernel.MAG_SGY] = 0.0

    @staticmethod
    def upgrade_snapshot(estimator: dict[str, Any]) -> dict[str, Any]:
        """A handover snapshot's estimator arrays (``MekfState`` as lists) from an aligner of an
        earlier scalar layout, in this one's: slots were only ever appended (30 before the fault
        checks, session 20; 40 before the rest detector's turn test, session 21; 46 before the
        bias floor a rest's turn sets, session 22; 54 before the field's heading over a rest and
        71 before its split, session 23; 78 before the gait, session 24), and those appended
        since take a fresh block's values
        (checks that never fired), but the rest detector's fast low-pass, which takes the slow
        one's (the same specific force, body); a rest under way has the field's heading fitted
        from the handover on. Any other snapshot is returned as it is (``Device.resume`` judges
        its shapes)."""
        sc = estimator.get("sc") if isinstance(estimator, dict) else None
        if not isinstance(sc, list) or len(sc) not in OLDER_SCALAR_LENGTHS:
            return estimator
        grown = list(sc) + kernel.new_scalars()[len(sc) :].tolist()
        acc_lp = estimator.get("acc_lp")
        if isinstance(acc_lp, list) and len(acc_lp) == 3:
            grown[kernel.REST_FLP : kernel.REST_FLP + 3] = acc_lp
        return {**estimator, "sc": grown}

    def forget_mag_reference(self, heading: bool) -> None:
        """The field the device reports changed (a new calibration, or none any more): the
        disturbance detector learns its reference afresh from the next samples (the strength is
        the calibration's, ``mag_ref_norm_uT``, when there is one), and with ``heading`` the next
        field's heading is taken as it is, as a first heading (one measurement's variance through
        the tilt's, ``mekf_kernel._heading_taken``; a heading read through no calibration can be
        off by anything, however certain the filter was of it),
        and the bias variance reopens to the cold prior: the bias learned from that heading is
        as wrong, and the accelerometer, the field and rest teach it again."""
        s = self.state
        s.sc[kernel.MAG_REF_N] = s.sc[kernel.MAG_REF_NORM] = s.sc[kernel.MAG_REF_DIP] = 0.0
        s.sc[kernel.MAG_CAND_SINCE] = math.nan
        s.sc[kernel.MAG_DISTURBED] = 0.0
        s.sc[kernel.REST_YT0] = math.nan  # the field's heading over a rest is fitted afresh
        if heading and s.initialised:
            s.sc[kernel.YAW_KNOWN] = 0.0
            v = self.params.bias_prior_rad_s**2
            for cv in (s.p, s.pb):
                for i in range(3, 6):
                    cv[i, i] = max(cv[i, i], v)  # P + a diagonal ≥ 0: still a covariance

    def known_bias(self) -> tuple[FloatArray, FloatArray] | None:
        """(bias, 1-σ), rad/s, FRD, when the estimate is good enough to start the device's next
        run from (every axis' σ of the published budget below ``bias_known_rad_s``)."""
        s = self.state
        if not s.initialised:
            return None
        sigma = np.sqrt(np.maximum(np.diag(s.pb)[3:], 0.0))
        if not np.all(sigma < self.params.bias_known_rad_s):
            return None
        return s.bias.copy(), sigma

    def start_from_bias(self, bias_frd_rad_s: FloatArray, sigma_frd_rad_s: FloatArray) -> None:
        """Begin the next start (before its first sample) from a remembered gyro bias: the
        bias, and its variance widened by the run-to-run repeatability. A cold start assumes
        zero ± ``bias_prior_rad_s`` instead; a gyro whose bias is several °/s (raw phone gyros)
        then turns its heading by that much per second until the magnetometer has taught the
        filter otherwise, which takes seconds (Android's own fusion starts from the bias it
        stored in an earlier run, too)."""
        s = self.state
        if s.initialised:
            raise RuntimeError("start_from_bias applies before the first sample of a start")
        var = np.asarray(sigma_frd_rad_s, dtype=np.float64) ** 2 + self.params.bias_repeatability_rad_s**2
        s.bias[:] = bias_frd_rad_s
        s.p[3:, 3:] = np.diag(var)
        s.pb[3:, 3:] = np.diag(var)
        s.sc[kernel.KEEP_BIAS] = 1.0
        s.sc[kernel.WARM] = 1.0  # checked the first time the device holds still (mekf_kernel)

    def _param_array(self) -> FloatArray:
        """The settings as the kernel takes them; filters with equal settings share one array
        (the kernel only reads it)."""
        values = tuple(float(getattr(self.params, name)) for name in kernel.PARAMS)
        par = _PARAM_ARRAYS.get(values)
        if par is None:
            par = np.array(values)
            if len(_PARAM_ARRAYS) < 256:
                _PARAM_ARRAYS[values] = par
        return par

    @property
    def at_rest(self) -> bool:
        return self.state.at_rest

    @property
    def mag_disturbed(self) -> bool:
        return self.state.mag_disturbed

    def run_device(self, t_s: FloatArray, acc_m_s2: FloatArray, gyr_rad_s: FloatArray, mag_uT: FloatArray | None, frame_m: FloatArray, cal: FloatArray, calibrated: bool) -> FloatArray:
        """One batch in the device's axes (``frame_m``: FRD from device), raw magnetometer with
        NaN rows where none (``cal``: hard-iron row, then soft-iron rows); returns the
        ``batch_kernel`` rows. The arrays are float64 in C order (``batch_kernel.as_samples``), as
        the decoders deliver them. The service's hot path: one compiled call; ``process`` is the
        same call with the identity frame and no calibration."""
        n = len(t_s)
        s = self.state
        s.sc[kernel.FIXED_REF] = self.mag_ref_norm_uT or 0.0
        rows = np.zeros((n, N_ROW))
        mag = mag_uT
        if mag is None:  # no magnetometer in the batch: NaN rows, made once per batch size
            mag = _NAN_ROWS.get(n)
            if mag is None:
                mag = np.full((n, 3), np.nan)
                if n <= 64:
                    _NAN_ROWS[n] = mag  # the kernel only reads it
        kernel.run_device(self._par, s.sc, s.q, s.bias, s.p, s.pb, s.acc_lp_n, s.gyr_lp, s.acc_lp, frame_m, cal, calibrated, t_s, acc_m_s2, gyr_rad_s, mag, rows)
        return rows

    def run_wire(
        self,
        buf: NDArray[np.uint8],
        cal: FloatArray,
        calibrated: bool,
        frame: int,
        has_last: bool,
        last_seq: int,
        last_t: float,
        thr: FloatArray,
        align: FloatArray,
        summary: FloatArray,
        last: FloatArray,
        out: NDArray[np.uint8],
    ) -> WireResult:
        """``mekf_kernel.run_wire``: RawBatch bytes to AttitudeBatch arrays, one compiled call."""
        s = self.state
        s.sc[kernel.FIXED_REF] = self.mag_ref_norm_uT or 0.0
        return kernel.run_wire(self._par, s.sc, s.q, s.bias, s.p, s.pb, s.acc_lp_n, s.gyr_lp, s.acc_lp, cal, calibrated, frame, buf, has_last, last_seq, last_t, thr, align, summary, last, out)  # type: ignore[no-any-return]


def euler_jacobian(q: FloatArray) -> FloatArray:
    """∂(roll, pitch, yaw)/∂δθ for a rotation error δθ in NED (ZYX Euler), 3×3."""
    return kernel.euler_j(np.asarray(q, dtype=np.float64))
