"""The neural field, one small config object per component (tiny-cuda-nn style): the
parameter layout (``params``), the encoding ψ = φ∘γ (``encoding``), the fused MLP
(``network``), the five-task loss (``loss``), Adam (``optim``), and the field that chains
them into one trainable object (``field``)."""
from .encoding import Encoding, EncodingConfig
from .field import FieldConfig, NeuralField
from .loss import Loss, LossConfig
from .network import Network, NetworkConfig
from .optim import Adam, OptimizerConfig
from .params import ParameterLayout

__all__ = ["Encoding", "EncodingConfig", "FieldConfig", "NeuralField", "Loss", "LossConfig",
           "Network", "NetworkConfig", "Adam", "OptimizerConfig", "ParameterLayout"]
