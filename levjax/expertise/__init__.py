r"""Three later answers to "which demonstrations can I trust", as levjax learners.

* **ILEED** — *Imitation Learning by Estimating Expertise of Demonstrators* (Beliaev,
  Shih, Ermon, Sadigh, Pedarsani; ICML 2022). Like leverages it needs only demonstrator
  ids. Demonstrator ``i`` has an embedding :math:`\omega_i`; its expertise in state
  :math:`s` is :math:`\sigma_i(s) = \mathrm{sigmoid}(\langle\omega_i, f_\phi(s)\rangle)`,
  and its actions are a mixture of the learned policy and a "random" action
  distribution:

  .. math::

      p_i(a \mid s) = \sigma_i(s)\,\pi_\theta(a \mid s) + (1 - \sigma_i(s))\,u(a).

  :math:`\pi_\theta`, :math:`f_\phi` and :math:`\omega` are fitted jointly by maximum
  likelihood. The paper (and its public code) handle discrete actions; here the action
  is the heading angle :math:`a = \theta = \mathrm{atan2}(\sin, \cos)`, the policy a
  Gaussian :math:`\mathcal N(\theta; \mu_\theta(s), s^2)` with one learned standard
  deviation, and :math:`u` the uniform density :math:`1/\pi` over the steering range
  :math:`[-\pi/2, \pi/2]` (a broad density that any action of a driver falls in). The
  With ``actions="box"`` (Gymnasium's continuous control, actions in ``[-1, 1]^p``) the
  policy is a diagonal Gaussian on the action and :math:`u` uniform on the box. The
  *expertise* of demonstrator ``i`` is the mean of :math:`\sigma_i(s)` over its own
  states — reported beside the leverages.
* **DWBC** — *Discriminator-Weighted Behavioral Cloning* (Xu, Zhan, Yin, Qin; ICML
  2022). It needs a small **labelled** expert set :math:`D_e` beside the pooled data
  :math:`D_o`: a discriminator :math:`d(s, a, \log\pi(a \mid s))` is trained by
  positive-unlabelled learning to tell :math:`D_e` from :math:`D_o`, and its output
  weights the behaviour-cloning loss. With the safe demonstrators as :math:`D_e` it is an
  **oracle**: it uses labels no other learner here sees. Losses as in the authors'
  implementation (class prior :math:`\eta = 0.5`, :math:`\alpha = 7.5`, :math:`d`
  clipped to ``[0.1, 0.9]``, :math:`\log\pi` normalised from ``[-20, 10]`` to
  ``[0, 1]``, pooled points with :math:`d < 0.5` dropped from the policy loss):

  .. math::

      L_d &= \eta\,E_e[-\log d] + E_o[-\log(1 - d)] - \eta\,E_e[-\log(1 - d)], \\
      L_\pi &= \alpha E_e[-\log\pi] - E_e\Big[-\log\pi\,\big(\tfrac{\eta}{d(1-d)} + 1\big)\Big]
              + E_o\Big[-\log\pi\,\big(\tfrac{1}{1-d} - 1\big)\Big].

  The discriminator is updated every step (the authors' code updates it every 100
  policy steps of a much longer run); the Gaussian policy is the same as ILEED's.

* **BCND** — *Behavioral Cloning from Noisy Demonstrations* (Sasaki & Yamashina; ICLR
  2021). It needs neither ids nor labels: an ensemble of networks is trained by
  behaviour cloning, then again with every demonstrated action weighted by the previous
  ensemble's likelihood of it, a few rounds (:func:`train_bcnd`). Its policy is the
  ensemble's mean output (:class:`BCNDPolicy`, :func:`apply_bcnd`).

ILEED and DWBC train with Adam (the same step size, epochs and minibatches as the leveraged DNN
they are compared with), ``tanh`` MLPs as :class:`levjax.nn.MLP`, and return an
:class:`levjax.nn.MLPPolicy` whose output ``(cos μ, sin μ)`` drives the simulator, so
they save, load and evaluate like every other network (:func:`levjax.nn.apply_mlp`).
A batch of keys trains one model per key in one ``vmap``.
"""

from levjax.expertise._bcnd import BCNDPolicy, BCNDResult, apply_bcnd, train_bcnd
from levjax.expertise._common import (
    ACTIONS,
    DWBC_ALPHA,
    DWBC_ETA,
    angle_log_density,
    box_log_density,
)
from levjax.expertise._dwbc import DWBCResult, train_dwbc
from levjax.expertise._ileed import ILEEDResult, train_ileed

__all__ = [
    "ACTIONS",
    "BCNDPolicy",
    "BCNDResult",
    "DWBC_ALPHA",
    "DWBC_ETA",
    "DWBCResult",
    "ILEEDResult",
    "angle_log_density",
    "apply_bcnd",
    "box_log_density",
    "train_bcnd",
    "train_dwbc",
    "train_ileed",
]
