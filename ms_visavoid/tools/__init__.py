"""Tools around a task and its policies: ``evaluation`` (the dissertation's evaluation of any policy, one path for
all), ``viz`` (Rerun recordings of episodes), ``demos`` (the expert's demonstrations in ManiSkill's trajectory format)
and ``replay_trajectory`` (ManiSkill's replay with these tasks registered). May import every other part of the
package; nothing in the package imports them but each other.
"""
