"""Worked solutions to the exercises of notebooks/05_madqn_loop.ipynb.

Each answer is worked out by hand (plain Python arithmetic, no torch); tests/test_exercises.py checks them against
platoon.madqn and platoon.dqfd (step 5b) themselves: `madqn.td_target` on a stand-in network with known Q-values,
`dqfd.margin_loss`, a spy on `madqn.update_target` during a real `train` run, and the demonstration buffer,
`dqfd.mixed_batch` and the rows a real run draws from the demonstrations.
"""


# ----- Exercise 1: two TD targets by hand (Alg. 1 lines 14-18) ------------------------------------------------------
def td_target_by_hand(reward: float = 5.0, q_next=(0.2, 0.5, -0.1, 0.4, 0.0), terminated: bool = False,
                      gamma: float = 0.99, reward_scale: float = 0.01) -> float:
    """y for one transition, in the learner's units: the reward is scaled first (`learn` multiplies it by
    reward_scale before `td_target`), then

        y = scale r                          if s' is terminal,
        y = scale r + γ max_a' Q(s', a'; ζ⁻)  otherwise (Alg. 1 lines 14-18).

    With the defaults: 0.01 x 5 = 0.05; non-terminal 0.05 + 0.99 x 0.5 = 0.545; terminal 0.05. With
    reward_scale = 1.0 (the env's units, as in the notebook's worked example): 5 + 0.99 x 0.5 = 5.495. Only the
    reward is scaled, not the bootstrapped term: the target network's Q-values are already in the learner's units."""
    r = reward_scale * reward
    if terminated:
        return r
    return r + gamma * max(q_next)


# ----- Exercise 2: DQfD's large-margin loss by hand -----------------------------------------------------------------
def margin_loss_by_hand(q=(0.10, 0.30, 0.28, 0.20, 0.05), expert_actions=(1, 2, 4), margin: float = 0.05) -> list:
    """J_E = max_a [Q(s, a) + l(a_E, a)] - Q(s, a_E), l = margin for a != a_E, 0 for a = a_E (Hester et al. 2018,
    Eq. 2), for one state's Q-values and each expert action in turn.

    Q + l for a_E = IDLE (1): (0.15, 0.30, 0.33, 0.25, 0.10), max 0.33, J_E = 0.33 - 0.30 = 0.03: IDLE is the
    greedy action but leads LANE_RIGHT by only 0.02 < 0.05. a_E = LANE_RIGHT (2): max(0.15, 0.35, 0.28, 0.25, 0.10)
    - 0.28 = 0.07. a_E = SLOWER (4): max(0.15, 0.35, 0.33, 0.25, 0.05) - 0.05 = 0.30. J_E >= 0 always (the max
    includes a = a_E itself, which adds 0), and J_E = 0 exactly when Q(s, a_E) >= Q(s, a) + margin for every other
    a: the expert's action must lead by the margin, not just be the argmax."""
    losses = []
    for expert in expert_actions:
        best = max(q[a] + (0.0 if a == expert else margin) for a in range(len(q)))
        losses.append(best - q[expert])
    return losses


# ----- Exercise 3: how many target copies a run makes ---------------------------------------------------------------
def target_copies(pretrain_steps: int = 5000, target_period: int = 500, env_steps: int = 20_000,
                  demos: bool = True) -> int:
    """The number of ζ⁻ <- ζ copies (`update_target` calls) of a fresh (not resumed) run: one when the networks are
    built (Alg. 1 line 1); with demonstrations, one every N⁻ pre-training steps and one when pre-training ends
    (even with 0 steps); then one every N⁻ env steps, counted over the whole run (lines 21-23).

        copies = 1 + [demos] (floor(P / N⁻) + 1) + floor(T / N⁻).

    The default run: 1 + (10 + 1) + floor(T / 500); T <= 200 x 100 = 20,000 env steps gives at most
    1 + 11 + 40 = 52. The paper preset (no demonstrations): 1 + 40 = 41 at most. Early crashes make T smaller, and
    so fewer copies: N⁻ counts env steps, not episodes."""
    return 1 + ((pretrain_steps // target_period + 1) if demos else 0) + env_steps // target_period


# ----- Exercise 4: counting demonstration transitions ---------------------------------------------------------------
def demo_counts(demo_episodes: int = 100, duration: int = 100, n_agents: int = 4, batch_size: int = 128,
                demo_fraction: float = 0.5, pretrain_steps: int = 5000, env_steps: int = 20_000,
                warmup_steps: int = 1000) -> dict:
    """What the demonstration buffer holds and how often its transitions are drawn, if no scripted episode crashes
    (every episode then lasts `duration` steps, and each step stores one transition per agent).

    - transitions: 100 x 100 x 4 = 40,000 (the buffer's capacity is exactly this, so nothing is overwritten);
    - a mixed minibatch takes its last round(0.5 x 128) = 64 rows from the demonstrations, 64 from the replay;
    - pre-training draws 5,000 x 128 = 640,000 rows, 16 per demonstration transition on average;
    - after the warm-up every env step makes one gradient step (from step warmup + 1 on, if the replay holds a
      minibatch), each with 64 demonstration rows: (20,000 - 1,000) x 64 / 40,000 = 30.4 more per transition in a
      run of 20,000 env steps. Every demonstration is seen about 46 times. (The previous default, preset dqfd-20:
      20 episodes, a quarter of each minibatch: 8,000 transitions, 32 rows, 80 + 76 = about 156 draws each.)
    """
    transitions = demo_episodes * duration * n_agents
    demo_rows = round(demo_fraction * batch_size)
    gradient_steps = max(env_steps - warmup_steps, 0)
    return {"transitions": transitions, "demo_rows": demo_rows, "replay_rows": batch_size - demo_rows,
            "pretrain_draws_per_transition": pretrain_steps * batch_size / transitions,
            "training_draws_per_transition": gradient_steps * demo_rows / transitions}
