"""The time-dependent SuperCam variants of the source thesis (ch. 7), all on the last T frames
``[B, T, 3, 88, 200]`` (default T = 4):

- ``supercam3d``: 3D convolutions over time and space (the CIL kernel/stride plan in space, 32 -> 256
  filters, batch norm + ReLU), FC 512 x2, concat speed, FC 512, four branches FC 256 x2 -> 3 (§7.2).
- ``supercam_lstm``: the 2D CIL conv stack shared across the T frames, FC 512 x2 per frame, an LSTM over
  time whose last output is concatenated with the speed embedding, FC 512, the branches (§7.3).
- ``supercam_lstm_attn``: the same with Bahdanau additive attention over the LSTM outputs, the query
  being the last output; the context vector replaces the last output (§7.4).

Choices where the thesis is silent or not realisable: 88x200 cannot take 8 VALID stride-2 convolutions,
so the spatial plan is the CIL one (strides 2,1,2,1,2,1,1,1); in time the kernel is min(3, T) with
"same" padding and stride 2 on the spatially strided layers (T=4 -> 2 -> 1 -> 1), so the flattened
feature is as small as the CIL one. FC layers are the reference's FC -> dropout -> ReLU (no batch norm),
as in ``cil``. The speed head reads the temporal image feature only, as in ``cil``.
"""
from dataclasses import dataclass
from typing import List, Tuple

import torch
from torch import nn

from inference.errors import UserError
from models.common import CIL_CONVS, Branches, ConvStack2d, check_inputs, conv_out, init_weights, mlp, scaled


@dataclass(frozen=True)
class SuperCamConfig:
    sequence_length: int = 4  # T frames, newest last (thesis ch. 7)
    width: float = 1.0
    image_fc: Tuple[int, ...] = (512, 512)
    speed_fc: Tuple[int, ...] = (128, 128)
    join_fc: int = 512
    branch_fc: Tuple[int, ...] = (256, 256)
    speed_head_fc: Tuple[int, ...] = (256, 256)
    lstm_hidden: int = 512  # LSTM variants: hidden size (= the per-frame FC 512 of §7.3)
    attention_dim: int = 256  # attention variant: size of the additive-attention hidden layer
    # Dropout as in cil (imitation-learning reference keep-probabilities).
    conv_dropout: float = 0.0
    image_fc_dropout: float = 0.3
    speed_fc_dropout: float = 0.5
    join_dropout: float = 0.5
    branch_dropout: float = 0.5
    speed_norm_mps: float = 10.0  # as in cil: ModelMetadata's default
    input_height: int = 88
    input_width: int = 200
    # Seconds between the frames of the input sequence as trained (finetune sets it from the training data's
    # frame interval; the thesis's data ran at 10 fps = 0.1 s). The runtime feeds the history at this spacing
    # whatever the camera's rate. 0 = consecutive frames at whatever rate they come (an untrained instance).
    frame_spacing_s: float = 0.0


class ConvStack3d(nn.Module):
    """8 Conv3d -> BatchNorm3d -> dropout -> ReLU over (T, H, W); see the module docstring for strides."""

    def __init__(self, c: SuperCamConfig):
        super().__init__()
        layers: List[nn.Module] = []
        c_in, t, h, w = 3, c.sequence_length, c.input_height, c.input_width
        kt = min(3, c.sequence_length)
        pt = kt // 2
        for kernel, stride, channels in CIL_CONVS:
            c_out = scaled(channels, c.width)
            layers += [nn.Conv3d(c_in, c_out, (kt, kernel, kernel), (stride, stride, stride), (pt, 0, 0)),
                       nn.BatchNorm3d(c_out), nn.Dropout(c.conv_dropout), nn.ReLU(inplace=False)]
            c_in = c_out
            t, h, w = conv_out(t, kt, stride, pt), conv_out(h, kernel, stride), conv_out(w, kernel, stride)
        if min(t, h, w) < 1:
            raise UserError("input %dx%d x %d frames is too small for the 3D conv stack: use 88x200"
                            % (c.input_width, c.input_height, c.sequence_length))
        self.convs = nn.Sequential(*layers)
        self.out_shape = (c_in, t, h, w)  # T=4, 88x200 -> (256*width, 1, 2, 16)
        self.out_features = c_in * t * h * w

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.convs(x).flatten(1)  # (B, C*T'*H'*W')


class _SuperCamBase(nn.Module):
    arch = ""

    def __init__(self, config: SuperCamConfig):
        super().__init__()
        if config.sequence_length < 1:
            raise UserError("sequence_length %d < 1: use the number of frames (default 4)" % config.sequence_length)
        self.config = config
        self.sequence_length = config.sequence_length

    def _heads(self, n_feat: int) -> None:
        c = self.config
        self.speed_fc, n_spd = mlp(1, c.speed_fc, c.speed_fc_dropout)
        self.join, n_join = mlp(n_feat + n_spd, (c.join_fc,), c.join_dropout)
        self.branches = Branches(n_join, c.branch_fc, c.branch_dropout)
        body, n = mlp(n_feat, c.speed_head_fc, c.branch_dropout)
        self.speed_head = nn.Sequential(body, nn.Linear(n, 1))

    def features(self, image: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def forward(self, image: torch.Tensor, speed: torch.Tensor, command: torch.Tensor):
        """image (B,T,3,88,200) RGB [0,1], newest frame last; speed (B,1) m/s; command (B,) int64 2..5 ->
        controls (B,3), branches (B,4,3), speed_pred (B,1) m/s."""
        check_inputs(image, speed, command, 5)
        x = self.features(image)  # (B, F)
        s = self.speed_fc(speed / self.config.speed_norm_mps)  # (B, 128)
        j = self.join(torch.cat([x, s], dim=1))  # (B, 512)
        controls, branches = self.branches(j, command)  # (B, 3), (B, 4, 3)
        speed_pred = self.speed_head(x) * self.config.speed_norm_mps  # (B, 1) m/s
        return controls, branches, speed_pred


class SuperCam3D(_SuperCamBase):
    arch = "supercam3d"

    def __init__(self, config: SuperCamConfig = SuperCamConfig()):
        super().__init__(config)
        self.image = ConvStack3d(config)
        self.image_fc, n_img = mlp(self.image.out_features, config.image_fc, config.image_fc_dropout)
        self._heads(n_img)
        init_weights(self)

    def features(self, image: torch.Tensor) -> torch.Tensor:
        x = image.transpose(1, 2)  # (B, 3, T, H, W): Conv3d wants channels before time
        return self.image_fc(self.image(x))  # (B, 512)


class SuperCamLSTM(_SuperCamBase):
    arch = "supercam_lstm"

    def __init__(self, config: SuperCamConfig = SuperCamConfig()):
        super().__init__(config)
        c = config
        self.image = ConvStack2d(c.width, c.conv_dropout, c.input_height, c.input_width)
        self.image_fc, n_img = mlp(self.image.out_features, c.image_fc, c.image_fc_dropout)
        self.lstm = nn.LSTM(n_img, c.lstm_hidden, batch_first=True)
        self._heads(c.lstm_hidden)
        init_weights(self)

    def sequence(self, image: torch.Tensor) -> torch.Tensor:
        c = self.config
        t = self.sequence_length
        x = image.reshape(-1, 3, c.input_height, c.input_width)  # (B*T, 3, H, W): one conv stack for all frames
        x = self.image_fc(self.image(x))  # (B*T, 512)
        out, _ = self.lstm(x.reshape(-1, t, x.shape[1]))  # (B, T, H_lstm)
        return out

    def features(self, image: torch.Tensor) -> torch.Tensor:
        return self.sequence(image)[:, -1]  # (B, H_lstm): output at the newest frame


class SuperCamLSTMAttn(SuperCamLSTM):
    arch = "supercam_lstm_attn"

    def __init__(self, config: SuperCamConfig = SuperCamConfig()):
        super().__init__(config)
        h, a = config.lstm_hidden, config.attention_dim
        self.attn_keys = nn.Linear(h, a, bias=False)
        self.attn_query = nn.Linear(h, a)
        self.attn_score = nn.Linear(a, 1, bias=False)
        init_weights(self)

    def attention(self, out: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
        """Bahdanau et al. 2015: score_t = v . tanh(W_k h_t + W_q h_T); returns context (B,H), weights (B,T)."""
        query = self.attn_query(out[:, -1]).unsqueeze(1)  # (B, 1, A)
        score = self.attn_score(torch.tanh(self.attn_keys(out) + query)).squeeze(2)  # (B, T)
        weights = torch.softmax(score, dim=1)  # (B, T)
        context = (weights.unsqueeze(2) * out).sum(dim=1)  # (B, H)
        return context, weights

    def features(self, image: torch.Tensor) -> torch.Tensor:
        return self.attention(self.sequence(image))[0]  # (B, H_lstm)
