"""Operations on the final triangle mesh (decimation)."""
