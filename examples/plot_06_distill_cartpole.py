"""
Distilling a DQN policy on CartPole
===================================

:func:`~sklearn_qbsp.rl.distill` plays an environment, labels every visited state with a
DQN oracle's Q-values and streams them into a Q-BSP student with ``partial_fit``, the first
batch played by the oracle and the later ones by a DAgger mixture of oracle and student.
This example distils the oracle shipped for ``CartPole-v1`` with a budget small enough for
the documentation build (a few thousand steps instead of the default ``8 x 5000``), then
reads the student's rules and draws its action map beside the oracle's.

It needs the ``rl`` extra (gymnasium and PyTorch). ``qbsp distill CartPole-v1`` runs the
same loop from the shell with the default budget.
"""

# %%
# Distilling with a small budget
# ------------------------------
# ``iterations`` batches of ``batch_size`` steps; the fidelity is measured on ``test_size``
# held-out oracle transitions and the return on ``eval_episodes`` episodes per iteration.
# These four parameters set the cost of the run: the values below trade the quality of the
# student, and the precision of its figures, for a run of seconds. ``seed`` fixes the
# rollouts, the evaluation episodes and the student's own random state.
import matplotlib.pyplot as plt
import numpy as np
import pandas as pd

from sklearn_qbsp import export_text, plot_partition
from sklearn_qbsp.rl import distill, evaluate_policy, load_oracle

oracle = load_oracle("CartPole-v1")
student, history = distill("CartPole-v1", oracle, iterations=3, batch_size=1000,
                           test_size=2000, eval_episodes=5, seed=0, progress=False)

# One row per iteration: who acted, the rows learnt so far, the fidelity to the oracle on
# the held-out transitions (MAE and RMSE of the Q-values, share of states where the greedy
# actions agree) and the student's return. distill keeps the iterate with the best return.
print(pd.DataFrame(history).round(3).to_string(index=False))

# %%
# The default student is a :class:`~sklearn_qbsp.DuelingQBSPRegressor`: a tree of the state
# value and, with two actions, one tree of the gap between the actions' Q-values, whose sign
# alone decides the action. The return of the kept student over more episodes than the
# iterations used (an episode of CartPole-v1 is capped at 500 steps):
mean_return, std_return = evaluate_policy("CartPole-v1", student, n_episodes=10, seed=0)
print(f"{student.get_n_leaves()} leaves in all; "
      f"return {mean_return:.1f} +/- {std_return:.1f} over 10 episodes")

# %%
# The rules that act
# ------------------
# ``export_text(student)`` prints both trees; the value tree does not change the action, so
# only the acting tree, ``Q(push_left) - Q(push_right)``, is printed here: the student pushes
# left where its leaf value is positive.
features = ["cart_position", "cart_velocity", "pole_angle", "pole_angular_velocity"]
actions = ["push_left", "push_right"]
print(export_text(student.advantage_, feature_names=features))

# %%
# The action map
# --------------
# CartPole has four state features, so a picture is a 2-D slice: the two features the acting
# tree's cuts use most (its impurity importances) vary along the axes, and the other two are
# held at the student's training means (the default of ``plot_partition``).
# :func:`~sklearn_qbsp.plot_partition` draws the student's exact cells coloured by its greedy
# action, the oracle's greedy action on a grid beside them, and the share of the grid where
# they agree in the title.
top_two = np.sort(np.argsort(-student.feature_importances_)[:2])
plot_partition(student, features=tuple(int(f) for f in top_two), oracle=oracle,
               feature_names=features, action_names=actions)
plt.show()

# %%
# With this budget the student has seen only a few thousand states, and its figures above
# are those of a short, noisy run. The user guide's *Distilling a DQN policy* section and
# the :doc:`benchmarks page </benchmarks>` give the student of the default budget, measured
# over several seeds and 100 episodes.
